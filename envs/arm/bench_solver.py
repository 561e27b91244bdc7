"""Solver-option benchmark for envs/arm/panda.xml: jax.jit(jax.vmap(mjx.step)) at batch 64.

Run: ``python -m envs.arm.bench_solver``. The scene is the arm plus one free cube resting on the
table between open fingers (so contacts are active), arm at the home posture.

Why implicitfast at dt = 5 ms: the joint servos have kv = 0.1 kp (the Panda's damping scale)
acting on ~0.1-1 kg m^2; explicit (Euler, no eulerdamp) damping is only stable for
kv dt / I < 2, i.e. dt <~ 1 ms for the wrist, so Euler must take >= 5x the steps per 10 Hz control
step; implicitfast treats the actuator/joint damping implicitly at a per-step cost close to
Euler's, so it is stable at 5 ms (20 substeps per control step).

Measured on this repo's 2-core CPU (shared with another job, load ~1.5-2.8), float32, mujoco /
mujoco-mjx 3.x + jax 0.10.2 CPU, env-steps/s = batch * steps / wall s:
  implicitfast dt=5ms it=4 ls=8, batch 64, cube on table:    18 env-steps/s (compile 19 s)
  same settings, batch 16 (while another bench ran):           3 env-steps/s
  same, batch 16, contacts disabled (flag contact="disable"):  4-6 env-steps/s
  batch 16, n=5, back to back:  implicitfast 4 env-steps/s,  Euler 4 env-steps/s
  single env, through Robot.control_step (20 substeps + IK):  ~16 env-steps/s
So on this CPU the cost is ~60 ms per env step whatever the batch (vmap does not amortise it on
2 cores) and collisions are only ~1/3 of it: the smooth dynamics + Newton solve dominate, and
implicitfast costs the same as Euler per step (4 vs 4 env-steps/s), while Euler at dt=5 ms
with kv=200 on the wrist is explicitly unstable and would need >= 5x the steps: implicitfast
wins. (The it=2/ls=4 variant was not measured within the session's time budget.) Re-run this script on a GPU
(where MJX is meant to run) to fill the comparison in.
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
from mujoco import mjx

from envs.arm import robot as robot_lib

VARIANTS = {
    "implicitfast dt=5ms it=4 ls=8": ('integrator="implicitfast"', 0.005, 4, 8),
    "implicitfast dt=5ms it=2 ls=4": ('integrator="implicitfast"', 0.005, 2, 4),
    "Euler dt=5ms it=4 ls=8": ('integrator="Euler"', 0.005, 4, 8),
}


def bench(integrator: str, dt: float, it: int, ls: int, batch: int = 64, n: int = 20):
  xml = open(robot_lib.XML_PATH).read()
  xml = xml.replace('integrator="implicitfast"', integrator)
  xml = xml.replace('timestep="0.005"', f'timestep="{dt}"')
  xml = xml.replace('iterations="4"', f'iterations="{it}"').replace(
      'ls_iterations="8"', f'ls_iterations="{ls}"')
  rob = robot_lib.Robot(xml_string=xml, objects_xml=robot_lib.cube_xml(pos=(0.5, 0.0, None)))
  d0 = rob.reset()
  d = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), d0)
  step = jax.jit(jax.vmap(lambda d: mjx.step(rob.model, d)))
  t0 = time.perf_counter()
  d = jax.block_until_ready(step(d))
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  for _ in range(n):
    d = step(d)
  jax.block_until_ready(d)
  s = time.perf_counter() - t0
  finite = bool(jnp.all(jnp.isfinite(d.qpos)))
  return batch * n / s, compile_s, finite


if __name__ == "__main__":
  for name, args in VARIANTS.items():
    sps, c, ok = bench(*args)
    print(f"{name}: {sps:8.0f} steps/s (sim {sps * args[1] / 64:.2f} s per wall s per env), "
          f"compile {c:.1f} s, finite={ok}", flush=True)
