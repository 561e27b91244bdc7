<!--
  A 7-DOF arm with Franka Panda kinematics and a parallel-jaw gripper, authored for MJX speed.

  Kinematics: the Panda's modified (Craig) DH parameters, one body per link, every joint a hinge
  about its body's z axis: d1=0.333, d3=0.316, a4=0.0825, a5=-0.0825, d5=0.384, a7=0.088,
  flange d=0.107; the TCP site ("tcp") is 0.1034 m below the flange, between the finger pads.
  Link masses are the Panda's (Gaz et al. 2019) with rough diagonal inertias; arm bodies have
  gravcomp="1" because the real Panda compensates gravity in firmware, so the position servos
  do not sag and IK does not need an integrator.

  Collision (MJX cost grows with the number of candidate geom pairs):
    * arm link capsules: contype=0 conaffinity=0 -- they collide with nothing (visual/group 1);
    * finger pads: contype=2 conaffinity=1 -- they touch objects and the table, not each other;
    * hand box: contype=4 conaffinity=0 -- objects only (the pads reach the table 6 cm before it
      could, so hand-table pairs would only add 4 contact slots = 16 constraint rows);
    * the table top: a plane (contype=1 conaffinity=2), the cheapest MJX collider (box-box is the
      costliest); the table box itself is visual only.
    * task objects (added by robot.load_model's objects_xml): contype=1 conaffinity=7, they touch
      the table, the hand/fingers and each other.

  Actuators: position servos, kp/kv after the Panda's stiffness scale, force limits 87 Nm
  (joints 1-4) and 12 Nm (joints 5-7); the gripper is one position actuator on a tendon that
  averages the two finger slides (0..0.04 m each), with an equality constraint coupling them.

  Joint limits are not solver constraints (flag limit="disable", 9 fewer constraint rows): the
  servos' ctrlrange equals the joint range and IK clamps its targets, so the joints stay inside.

  Solver options: implicitfast (implicit actuator/joint damping: stable at dt = 5 ms with kv =
  0.1 kp, where explicit Euler without eulerdamp is not), Newton with 4 iterations / 8 line-search
  iterations, pyramidal cones; CPU measurements in envs/arm/bench_solver.py's docstring.
-->
<mujoco model="panda_mjx">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" solver="Newton" iterations="4"
          ls_iterations="8" cone="pyramidal">
    <flag eulerdamp="disable" limit="disable"/>
  </option>

  <!-- Unused by the geoms: mjx.ray (envs/arm/camera.py) indexes mat_rgba, which needs nmat >= 1. -->
  <asset>
    <material name="unused" rgba="1 1 1 1"/>
  </asset>

  <default>
    <joint armature="0.1" damping="0"/>
    <geom contype="0" conaffinity="0" group="1" density="0"/>
    <default class="link">
      <geom type="capsule" contype="0" conaffinity="0" group="1" rgba="0.9 0.9 0.9 1"/>
    </default>
    <default class="pad">
      <geom type="box" contype="2" conaffinity="1" group="3" condim="3" friction="1.5 0.01 0.001"
            solref="0.01 1" solimp="0.95 0.99 0.001" rgba="0.2 0.2 0.2 1"/>
    </default>
    <default class="finger">
      <joint type="slide" range="0 0.04" armature="0.05" damping="0"/>
    </default>
  </default>

  <worldbody>
    <light name="top" pos="0.5 0 1.5" dir="0 0 -1" directional="true"/>
    <camera name="front" pos="1.45 0 0.75" xyaxes="0 1 0 -0.45 0 1" fovy="45"/>
    <camera name="top" pos="0.5 0 1.3" xyaxes="0 -1 0 1 0 0" fovy="45"/>
    <geom name="table_top" type="plane" size="0.6 0.7 0.01" pos="0.45 0 0" contype="1"
          conaffinity="2" condim="3" friction="1 0.005 0.0001" group="0" rgba="0.6 0.5 0.4 1"/>
    <geom name="table" type="box" size="0.6 0.7 0.02" pos="0.45 0 -0.0201" group="2"
          rgba="0.6 0.5 0.4 1"/>

    <body name="link0" pos="0 0 0">
      <geom class="link" fromto="0 0 0 0 0 0.14" size="0.07"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial pos="0.0039 0.0021 -0.1528" mass="4.970" diaginertia="0.703 0.706 0.0091"/>
        <joint name="joint1" range="-2.8973 2.8973"/>
        <geom class="link" fromto="0 0 -0.19 0 0 -0.02" size="0.06"/>
        <body name="link2" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
          <inertial pos="-0.0031 -0.0287 0.0034" mass="0.646" diaginertia="0.0080 0.0280 0.0260"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom class="link" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
          <geom class="link" fromto="0 0 0 0 -0.2 0" size="0.06"/>
          <body name="link3" pos="0 -0.316 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
            <inertial pos="0.0275 0.0393 -0.0661" mass="3.228" diaginertia="0.0372 0.0361 0.0108"/>
            <joint name="joint3" range="-2.8973 2.8973"/>
            <geom class="link" fromto="0 0 -0.12 0 0 -0.04" size="0.055"/>
            <body name="link4" pos="0.0825 0 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
              <inertial pos="-0.0532 0.1043 0.0275" mass="3.587" diaginertia="0.0259 0.0196 0.0363"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom class="link" fromto="0 0 -0.055 0 0 0.055" size="0.055"/>
              <geom class="link" fromto="-0.0825 0.08 0 -0.0825 0.2 0" size="0.05"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
                <inertial pos="-0.0119 0.0417 -0.1109" mass="1.225" diaginertia="0.0355 0.0294 0.0087"/>
                <joint name="joint5" range="-2.8973 2.8973"/>
                <geom class="link" fromto="0 0 -0.26 0 0 -0.05" size="0.05"/>
                <body name="link6" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                  <inertial pos="0.0601 -0.0141 -0.0105" mass="1.666" diaginertia="0.0020 0.0040 0.0054"/>
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom class="link" fromto="0 0 -0.03 0.088 0 -0.03" size="0.045"/>
                  <body name="link7" pos="0.088 0 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                    <inertial pos="0.0105 -0.0043 0.0617" mass="0.735" diaginertia="0.0126 0.0103 0.0045"/>
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <geom class="link" fromto="0 0 -0.02 0 0 0.09" size="0.04"/>
                    <site name="flange" pos="0 0 0.107"/>
                    <body name="hand" pos="0 0 0.107" quat="0.92387953 0 0 -0.38268343" gravcomp="1">
                      <inertial pos="-0.01 0 0.03" mass="0.73" diaginertia="0.0010 0.0025 0.0017"/>
                      <geom name="hand" type="box" pos="0 0 0.03" size="0.025 0.1 0.028" contype="4"
                            conaffinity="0" group="3" condim="3" rgba="0.9 0.9 0.9 1"/>
                      <site name="tcp" pos="0 0 0.1034" size="0.005"/>
                      <body name="left_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial pos="0 0.01 0.03" mass="0.015" diaginertia="2.4e-6 2.4e-6 7.5e-7"/>
                        <joint name="finger_left" class="finger" axis="0 1 0"/>
                        <geom class="link" fromto="0 0.012 0.0 0 0.012 0.025" size="0.01"/>
                        <geom name="left_pad" class="pad" pos="0 0.005 0.045" size="0.012 0.005 0.018"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial pos="0 -0.01 0.03" mass="0.015" diaginertia="2.4e-6 2.4e-6 7.5e-7"/>
                        <joint name="finger_right" class="finger" axis="0 -1 0"/>
                        <geom class="link" fromto="0 -0.012 0.0 0 -0.012 0.025" size="0.01"/>
                        <geom name="right_pad" class="pad" pos="0 -0.005 0.045" size="0.012 0.005 0.018"/>
                      </body>
                    </body>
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

  <tendon>
    <fixed name="grip">
      <joint joint="finger_left" coef="0.5"/>
      <joint joint="finger_right" coef="0.5"/>
    </fixed>
  </tendon>

  <equality>
    <joint joint1="finger_left" joint2="finger_right" polycoef="0 1 0 0 0" solref="0.01 1"/>
  </equality>

  <actuator>
    <position name="act1" joint="joint1" kp="4500" kv="450" forcerange="-87 87" ctrlrange="-2.8973 2.8973"/>
    <position name="act2" joint="joint2" kp="4500" kv="450" forcerange="-87 87" ctrlrange="-1.7628 1.7628"/>
    <position name="act3" joint="joint3" kp="3500" kv="350" forcerange="-87 87" ctrlrange="-2.8973 2.8973"/>
    <position name="act4" joint="joint4" kp="3500" kv="350" forcerange="-87 87" ctrlrange="-3.0718 -0.0698"/>
    <position name="act5" joint="joint5" kp="2000" kv="200" forcerange="-12 12" ctrlrange="-2.8973 2.8973"/>
    <position name="act6" joint="joint6" kp="2000" kv="200" forcerange="-12 12" ctrlrange="-0.0175 3.7525"/>
    <position name="act7" joint="joint7" kp="2000" kv="200" forcerange="-12 12" ctrlrange="-2.8973 2.8973"/>
    <position name="gripper" tendon="grip" kp="2000" kv="40" forcerange="-140 140" ctrlrange="0 0.04"/>
  </actuator>
</mujoco>
