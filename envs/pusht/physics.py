"""Push-T physics in MuJoCo MJX, tuned to behave like the reference's pymunk space.

The reference (diffusion_policy PushTEnv / gym-pusht) is a pymunk space with no gravity and
``damping = 0``: pymunk multiplies every dynamic body's velocity by ``damping ** dt = 0`` at
each 100 Hz step, so the T block only moves while something pushes it (quasi-static). All
shapes have pymunk's default friction 0 (the reference sets ``body.friction = 1``, an attribute
pymunk ignores; checked against gym-pusht 0.1.8 / pymunk 6.11), so contacts are frictionless.
The agent is a KINEMATIC disk (radius 15) driven by a PD law on its velocity; kinematic and
static bodies never collide in pymunk, so the agent passes through the walls.

Here:

* The block is a planar body (slide x, slide y, hinge z at the block's local origin, so
  ``qpos`` is literally the reference's ``(body.position, body.angle)``) with mass 1, moment
  3000 about its centre of gravity (0, 45), and the T as two boxes.
* The agent is a very heavy body (mass 1e4 per unit block mass) on two slide joints. Each 100
  Hz substep its velocity is set from the reference's PD law and, after the MuJoCo step, its
  position is overwritten with the exact kinematic update, so contacts cannot slow it: it is
  kinematic for all purposes, but its velocity enters the contact constraints (a mocap body's
  would not), which makes the block respond to the push within the same substep.
* The block's velocity is zeroed before every substep (pymunk's ``damping = 0``).
* Walls are four planes at the inner faces of the reference's wall segments (x, y = 7 and
  504); they collide with the block only. All contacts are frictionless (condim 1).
* Contacts use ``solref = (2 * dt, 1)`` -- the stiffest time constant MuJoCo allows, for which
  the constraint's reference acceleration cancels the approach velocity in one step, like
  pymunk's inelastic impulse -- and ``solimp = (0.95, 0.99, ...)`` (near-hard); 2 Newton
  iterations per substep. (Chosen by envs/pusht/fidelity.py against gym-pusht.)
* Block-wall contacts are much harder (``solimp`` 0.9999, taking precedence through geom
  priority) than agent-block ones: when the kinematic agent squeezes the block against a wall
  (the agent's disk reaches 8 px past the wall faces), the agent sinks into the block instead
  of driving the block through the wall. pymunk resolves such a squeeze erratically (the block
  jumps several pixels per substep), so trajectories there are not expected to agree.
* Internally lengths are in units of 128 pixels (a power of two, so converting to and from
  pixels is exact in floating point and a block at rest stays bit-identical).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from flax import struct
from mujoco import mjx

from envs.pusht import geometry

# Model length unit in pixels: positions are divided by this (exactly, a power of two).
UNIT = 128.0
# Agent mass relative to the block's (mass 1): large enough that the block cannot slow it
# (its position is overwritten with the kinematic update anyway).
AGENT_MASS = 1e4
# Half-thickness of the boxes along z: larger than the agent sphere's radius so sphere-box
# contacts are exactly the 2D circle-rectangle contacts.
_HALF_Z = 0.25


@struct.dataclass
class PhysState:
  """Everything the quasi-static Push-T physics needs (pixel units, float32).

  agent_pos: [2] agent disk centre.
  agent_vel: [2] agent velocity (pixels / s); the PD law integrates it.
  block_pose: [3] block local origin (pymunk ``body.position``) and angle (radians, unwrapped).
  """
  agent_pos: jax.Array
  agent_vel: jax.Array
  block_pose: jax.Array


def model_xml(sim_dt: float, solver_iterations: int, ls_iterations: int,
              contact_timeconst: float, contact_dampratio: float,
              contact_solimp: tuple[float, float, float],
              wall_solimp: tuple[float, float, float] = (0.9999, 0.9999, 0.001)) -> str:
  """The MJCF of the Push-T scene (lengths in units of UNIT pixels)."""
  u = 1.0 / UNIT
  bar, stem = (geometry.BLOCK_BOXES * u).tolist()  # (xmin, ymin, xmax, ymax) in the block frame

  def box(b, name):
    cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
    hx, hy = (b[2] - b[0]) / 2, (b[3] - b[1]) / 2
    return (f'<geom name="{name}" type="box" pos="{cx!r} {cy!r} 0" '
            f'size="{hx!r} {hy!r} {_HALF_Z}" contype="1" conaffinity="1"/>')

  lo, hi = float(geometry.WALL_LO * u), float(geometry.WALL_HI * u)
  cog = (geometry.BLOCK_COG * u).tolist()
  inertia_z = float(geometry.BLOCK_INERTIA * u * u)
  solimp = " ".join(repr(float(x)) for x in contact_solimp)
  wall = ('contype="1" conaffinity="0" priority="1" solimp="'
          + " ".join(repr(float(x)) for x in wall_solimp) + '"')
  return f"""
<mujoco model="pusht">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{sim_dt!r}" gravity="0 0 0" integrator="Euler" solver="Newton"
          iterations="{int(solver_iterations)}" ls_iterations="{int(ls_iterations)}"
          cone="pyramidal">
    <flag spring="disable" damper="disable" actuation="disable" limit="disable" equality="disable"
          frictionloss="disable" clampctrl="disable" eulerdamp="disable"/>
  </option>
  <default>
    <geom condim="1" friction="0 0 0" margin="0" solref="{contact_timeconst!r} {contact_dampratio!r}"
          solimp="{solimp}"/>
  </default>
  <worldbody>
    <geom name="wall_x_lo" type="plane" size="0 0 1" pos="{lo!r} 0 0" zaxis="1 0 0" {wall}/>
    <geom name="wall_x_hi" type="plane" size="0 0 1" pos="{hi!r} 0 0" zaxis="-1 0 0" {wall}/>
    <geom name="wall_y_lo" type="plane" size="0 0 1" pos="0 {lo!r} 0" zaxis="0 1 0" {wall}/>
    <geom name="wall_y_hi" type="plane" size="0 0 1" pos="0 {hi!r} 0" zaxis="0 -1 0" {wall}/>
    <body name="agent">
      <joint name="agent_x" type="slide" axis="1 0 0"/>
      <joint name="agent_y" type="slide" axis="0 1 0"/>
      <geom name="agent" type="sphere" size="{float(geometry.AGENT_RADIUS * u)!r}" mass="{AGENT_MASS!r}"
            contype="1" conaffinity="0"/>
    </body>
    <body name="block">
      <joint name="block_x" type="slide" axis="1 0 0"/>
      <joint name="block_y" type="slide" axis="0 1 0"/>
      <joint name="block_rot" type="hinge" axis="0 0 1"/>
      <inertial pos="{cog[0]!r} {cog[1]!r} 0" mass="{float(geometry.BLOCK_MASS)!r}"
                diaginertia="{inertia_z!r} {inertia_z!r} {inertia_z!r}"/>
      {box(bar, "bar")}
      {box(stem, "stem")}
    </body>
  </worldbody>
</mujoco>
"""


class Physics:
  """The compiled MJX model plus the quasi-static control step."""

  def __init__(self, sim_dt: float, substeps: int, kp: float, kv: float,
               solver_iterations: int, ls_iterations: int, contact_timeconst: float,
               contact_dampratio: float, contact_solimp: tuple[float, float, float],
               wall_solimp: tuple[float, float, float] = (0.9999, 0.9999, 0.001)):
    self.sim_dt = float(sim_dt)
    self.substeps = int(substeps)
    self.kp, self.kv = float(kp), float(kv)
    self.mj_model = mujoco.MjModel.from_xml_string(model_xml(
        sim_dt, solver_iterations, ls_iterations, contact_timeconst, contact_dampratio,
        contact_solimp, wall_solimp))
    self.model = mjx.put_model(self.mj_model)
    self._data0 = mjx.make_data(self.model)

  def pd_substep(self, pos, vel, target):
    """The reference's kinematic agent update for one substep (pymunk order)."""
    vel = vel + (self.kp * (target - pos) - self.kv * vel) * self.sim_dt
    return pos + vel * self.sim_dt, vel

  def step(self, phys: PhysState, target: jax.Array) -> PhysState:
    """`substeps` substeps of PD control + contact resolution towards agent `target`."""
    u = 1.0 / UNIT
    qpos = jnp.concatenate([phys.agent_pos * u, phys.block_pose[:2] * u, phys.block_pose[2:]])
    d = self._data0.replace(qpos=qpos.astype(self._data0.qpos.dtype))

    def sub(carry, _):
      d, pos, vel = carry
      new_pos, vel = self.pd_substep(pos, vel, target)
      qvel = jnp.concatenate([vel * u, jnp.zeros(3, vel.dtype)])
      d = d.replace(qpos=d.qpos.at[:2].set(pos * u), qvel=qvel)
      d = mjx.step(self.model, d)
      return (d, new_pos, vel), None

    (d, pos, vel), _ = jax.lax.scan(sub, (d, phys.agent_pos, phys.agent_vel), None,
                                    length=self.substeps)
    block = jnp.concatenate([d.qpos[2:4] * UNIT, d.qpos[4:5]])
    return PhysState(agent_pos=pos, agent_vel=vel, block_pose=block)

  def contact_penetration(self, phys: PhysState) -> jax.Array:
    """Deepest penetration (pixels, >= 0) among the contacts of a configuration."""
    u = 1.0 / UNIT
    qpos = jnp.concatenate([phys.agent_pos * u, phys.block_pose[:2] * u, phys.block_pose[2:]])
    d = mjx.kinematics(self.model, self._data0.replace(qpos=qpos))
    d = mjx.collision(self.model, d)
    return jnp.maximum(0.0, -jnp.min(d.contact.dist)) * UNIT
