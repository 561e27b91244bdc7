<!--
  A 16-DOF four-fingered hand (Allegro Hand kinematics) on a 6-DOF wrist, authored for MJX speed.

  Fingers: index (ff), middle (mf), ring (rf) and thumb (th), four hinges each, with the link
  lengths and joint limits of Wonik Robotics' Allegro Hand (public URDF, allegro_hand_description):
    fingers: abduction j0 [-0.47, 0.47], flexion j1 [-0.196, 1.61], j2 [-0.174, 1.709],
             j3 [-0.227, 1.618]; links 16.4 (knuckle) / 54 / 38.4 / 26.7 mm + a 12 mm tip;
             finger bases 45 mm apart across the front of the palm;
    thumb:   rotation j0 [0.263, 1.396], abduction j1 [-0.105, 1.163], flexion j2 [-0.189, 1.644],
             j3 [-0.162, 1.719]; links 17.7 / 51.4 / 42.3 mm + a 12 mm tip.
  Hand frame ("palm" body): fingers point along +x, the palm's grasping side faces -z, the thumb
  sits on the +y side. In the default wrist pose the palm faces the table (down).

  Wrist: three slides and three hinges (x, y, z, roll, pitch, yaw) driven by position servos: a
  floating hand as in Adroit's relocate, without an arm's reach limits. All hand bodies have
  gravcomp="1" (an arm or a real mount carries the hand's weight), so the servos do not sag.

  Collision (MJX cost grows with the number of candidate geom pairs):
    * hand geoms (phalanx capsules, fingertip spheres, palm box): contype=2 conaffinity=0 -- they
      touch objects only: never each other and never the table (the expert keeps the fingers
      above it, and hand-table pairs would add contacts that every step pays for);
    * the table top: a plane, contype=1 conaffinity=0;
    * task objects (spliced in at OBJECTS, qpos 22+): contype=1 conaffinity=3, they touch the
      table and the hand.
  Position actuators: finger kp 4 Nm/rad (the Allegro's ~0.7 Nm peak torque would need far lower
  gains than a simulated grasp of a 100 g object tolerates at 20 Hz), wrist kp 800 N/m and
  80 Nm/rad, implicit damping through joint damping.

  Solver options: implicitfast (joint damping and actuator gains integrated implicitly, stable
  without eulerdamp), Newton with 4 iterations and pyramidal cones as for the arm (measured in
  envs/arm/bench_solver.py), dt 5 ms: the largest step for the contacts' solref time constant of
  10 ms (MuJoCo wants at least 2 dt). With it the scripted relocate expert succeeds on 64 of 64
  seeds in MJX (tests/envs/test_hand.py runs 8).
-->
<mujoco model="allegro_like_hand">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" solver="Newton" iterations="4"
          ls_iterations="8" cone="pyramidal">
    <flag eulerdamp="disable" limit="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" density="0"/>
    <default class="phalanx">
      <geom type="capsule" size="0.0095" contype="2" conaffinity="0" condim="3"
            friction="1.2 0.01 0.001" solref="0.01 1" solimp="0.95 0.99 0.001" mass="0.02"
            rgba="0.15 0.15 0.15 1"/>
      <joint type="hinge" axis="0 1 0" armature="0.002" damping="0.08"/>
      <position kp="4" ctrllimited="true" forcelimited="true" forcerange="-2 2"/>
    </default>
    <default class="tip">
      <geom type="sphere" size="0.012" contype="2" conaffinity="0" condim="3"
            friction="1.5 0.01 0.001" solref="0.01 1" solimp="0.95 0.99 0.001" mass="0.01"
            rgba="0.9 0.9 0.9 1"/>
    </default>
    <default class="wrist_slide">
      <joint type="slide" armature="0.5" damping="60"/>
      <position kp="800" ctrllimited="true" forcelimited="true" forcerange="-200 200"/>
    </default>
    <default class="wrist_hinge">
      <joint type="hinge" armature="0.05" damping="6"/>
      <position kp="80" ctrllimited="true" forcelimited="true" forcerange="-20 20"/>
    </default>
  </default>

  <worldbody>
    <light name="top" pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <camera name="front" pos="0.6 0 0.45" xyaxes="0 1 0 -0.55 0 0.85" fovy="45"/>
    <camera name="top" pos="0 0 0.9" xyaxes="0 -1 0 1 0 0" fovy="45"/>
    <geom name="table_top" type="plane" size="0.4 0.4 0.01" contype="1" conaffinity="0"
          condim="3" friction="1 0.005 0.0001" rgba="0.6 0.5 0.4 1"/>

    <body name="mount" pos="0 0 0" gravcomp="1">
      <joint name="wrist_x" class="wrist_slide" axis="1 0 0" range="-0.3 0.3"/>
      <joint name="wrist_y" class="wrist_slide" axis="0 1 0" range="-0.3 0.3"/>
      <joint name="wrist_z" class="wrist_slide" axis="0 0 1" range="0.0 0.5"/>
      <inertial pos="0 0 0" mass="0.3" diaginertia="0.001 0.001 0.001"/>
      <body name="wrist_r1" gravcomp="1">
        <joint name="wrist_roll" class="wrist_hinge" axis="1 0 0" range="-1.6 1.6"/>
        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
        <body name="wrist_r2" gravcomp="1">
          <joint name="wrist_pitch" class="wrist_hinge" axis="0 1 0" range="-1.6 1.6"/>
          <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
          <body name="palm" gravcomp="1">
            <joint name="wrist_yaw" class="wrist_hinge" axis="0 0 1" range="-3.2 3.2"/>
            <geom name="palm" type="box" size="0.05 0.0565 0.0125" pos="0 0 0" contype="2"
                  conaffinity="0" condim="3" friction="1 0.01 0.001" mass="0.35"
                  rgba="0.2 0.2 0.25 1"/>
            <site name="palm_center" pos="0.03 0 -0.0125" size="0.005"/>
            <site name="grasp" pos="0.06 0 -0.06" size="0.006" rgba="0 1 0 0.5"/>
            <!-- index, middle, ring: bases at the front edge of the palm -->
            <body name="ff_base" pos="0.05 0.045 0" gravcomp="1">
              <joint name="ff_j0" class="phalanx" axis="0 0 1" range="-0.47 0.47"/>
              <geom class="phalanx" fromto="0 0 0 0.0164 0 0"/>
              <body name="ff_prox" pos="0.0164 0 0" gravcomp="1">
                <joint name="ff_j1" class="phalanx" range="-0.196 1.61"/>
                <geom class="phalanx" fromto="0 0 0 0.054 0 0"/>
                <body name="ff_mid" pos="0.054 0 0" gravcomp="1">
                  <joint name="ff_j2" class="phalanx" range="-0.174 1.709"/>
                  <geom class="phalanx" fromto="0 0 0 0.0384 0 0"/>
                  <body name="ff_dist" pos="0.0384 0 0" gravcomp="1">
                    <joint name="ff_j3" class="phalanx" range="-0.227 1.618"/>
                    <geom class="phalanx" fromto="0 0 0 0.0267 0 0"/>
                    <geom name="ff_tip" class="tip" pos="0.0267 0 0"/>
                    <site name="ff_tip" pos="0.0267 0 0" size="0.004"/>
                  </body>
                </body>
              </body>
            </body>
            <body name="mf_base" pos="0.05 0 0" gravcomp="1">
              <joint name="mf_j0" class="phalanx" axis="0 0 1" range="-0.47 0.47"/>
              <geom class="phalanx" fromto="0 0 0 0.0164 0 0"/>
              <body name="mf_prox" pos="0.0164 0 0" gravcomp="1">
                <joint name="mf_j1" class="phalanx" range="-0.196 1.61"/>
                <geom class="phalanx" fromto="0 0 0 0.054 0 0"/>
                <body name="mf_mid" pos="0.054 0 0" gravcomp="1">
                  <joint name="mf_j2" class="phalanx" range="-0.174 1.709"/>
                  <geom class="phalanx" fromto="0 0 0 0.0384 0 0"/>
                  <body name="mf_dist" pos="0.0384 0 0" gravcomp="1">
                    <joint name="mf_j3" class="phalanx" range="-0.227 1.618"/>
                    <geom class="phalanx" fromto="0 0 0 0.0267 0 0"/>
                    <geom name="mf_tip" class="tip" pos="0.0267 0 0"/>
                    <site name="mf_tip" pos="0.0267 0 0" size="0.004"/>
                  </body>
                </body>
              </body>
            </body>
            <body name="rf_base" pos="0.05 -0.045 0" gravcomp="1">
              <joint name="rf_j0" class="phalanx" axis="0 0 1" range="-0.47 0.47"/>
              <geom class="phalanx" fromto="0 0 0 0.0164 0 0"/>
              <body name="rf_prox" pos="0.0164 0 0" gravcomp="1">
                <joint name="rf_j1" class="phalanx" range="-0.196 1.61"/>
                <geom class="phalanx" fromto="0 0 0 0.054 0 0"/>
                <body name="rf_mid" pos="0.054 0 0" gravcomp="1">
                  <joint name="rf_j2" class="phalanx" range="-0.174 1.709"/>
                  <geom class="phalanx" fromto="0 0 0 0.0384 0 0"/>
                  <body name="rf_dist" pos="0.0384 0 0" gravcomp="1">
                    <joint name="rf_j3" class="phalanx" range="-0.227 1.618"/>
                    <geom class="phalanx" fromto="0 0 0 0.0267 0 0"/>
                    <geom name="rf_tip" class="tip" pos="0.0267 0 0"/>
                    <site name="rf_tip" pos="0.0267 0 0" size="0.004"/>
                  </body>
                </body>
              </body>
            </body>
            <!-- thumb: hangs from the +y edge of the palm's underside; j0 (rotation, about -x)
                 turns it from pointing sideways to pointing down, j1 (abduction) swings it
                 forward, j2/j3 curl it under the palm toward the fingers -->
            <body name="th_base" pos="-0.005 0.045 -0.0125" gravcomp="1">
              <joint name="th_j0" class="phalanx" axis="-1 0 0" range="0.263 1.396"/>
              <geom class="phalanx" fromto="0 0 0 0 0.0177 0"/>
              <body name="th_prox" pos="0 0.0177 0" gravcomp="1">
                <joint name="th_j1" class="phalanx" axis="0 0 -1" range="-0.105 1.163"/>
                <geom class="phalanx" fromto="0 0 0 0 0.0514 0"/>
                <body name="th_mid" pos="0 0.0514 0" gravcomp="1">
                  <joint name="th_j2" class="phalanx" axis="-1 0 0" range="-0.189 1.644"/>
                  <geom class="phalanx" fromto="0 0 0 0 0.0423 0"/>
                  <body name="th_dist" pos="0 0.0423 0" gravcomp="1">
                    <joint name="th_j3" class="phalanx" axis="-1 0 0" range="-0.162 1.719"/>
                    <geom class="phalanx" fromto="0 0 0 0 0.03 0"/>
                    <geom name="th_tip" class="tip" pos="0 0.03 0"/>
                    <site name="th_tip" pos="0 0.03 0" size="0.004"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <!-- OBJECTS -->
  </worldbody>

  <actuator>
    <position name="wrist_x" class="wrist_slide" joint="wrist_x" ctrlrange="-0.3 0.3"/>
    <position name="wrist_y" class="wrist_slide" joint="wrist_y" ctrlrange="-0.3 0.3"/>
    <position name="wrist_z" class="wrist_slide" joint="wrist_z" ctrlrange="0.0 0.5"/>
    <position name="wrist_roll" class="wrist_hinge" joint="wrist_roll" ctrlrange="-1.6 1.6"/>
    <position name="wrist_pitch" class="wrist_hinge" joint="wrist_pitch" ctrlrange="-1.6 1.6"/>
    <position name="wrist_yaw" class="wrist_hinge" joint="wrist_yaw" ctrlrange="-3.2 3.2"/>
    <position name="ff_j0" class="phalanx" joint="ff_j0" ctrlrange="-0.47 0.47"/>
    <position name="ff_j1" class="phalanx" joint="ff_j1" ctrlrange="-0.196 1.61"/>
    <position name="ff_j2" class="phalanx" joint="ff_j2" ctrlrange="-0.174 1.709"/>
    <position name="ff_j3" class="phalanx" joint="ff_j3" ctrlrange="-0.227 1.618"/>
    <position name="mf_j0" class="phalanx" joint="mf_j0" ctrlrange="-0.47 0.47"/>
    <position name="mf_j1" class="phalanx" joint="mf_j1" ctrlrange="-0.196 1.61"/>
    <position name="mf_j2" class="phalanx" joint="mf_j2" ctrlrange="-0.174 1.709"/>
    <position name="mf_j3" class="phalanx" joint="mf_j3" ctrlrange="-0.227 1.618"/>
    <position name="rf_j0" class="phalanx" joint="rf_j0" ctrlrange="-0.47 0.47"/>
    <position name="rf_j1" class="phalanx" joint="rf_j1" ctrlrange="-0.196 1.61"/>
    <position name="rf_j2" class="phalanx" joint="rf_j2" ctrlrange="-0.174 1.709"/>
    <position name="rf_j3" class="phalanx" joint="rf_j3" ctrlrange="-0.227 1.618"/>
    <position name="th_j0" class="phalanx" joint="th_j0" ctrlrange="0.263 1.396"/>
    <position name="th_j1" class="phalanx" joint="th_j1" ctrlrange="-0.105 1.163"/>
    <position name="th_j2" class="phalanx" joint="th_j2" ctrlrange="-0.189 1.644"/>
    <position name="th_j3" class="phalanx" joint="th_j3" ctrlrange="-0.162 1.719"/>
  </actuator>
</mujoco>
