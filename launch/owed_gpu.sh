#!/usr/bin/env bash
# The GPU results still owed (BENCHMARKS.md, "Still not measured on the GPU"), as one command for
# a lent one-GPU machine that returns only a few files from $OUT and may be cut off at any time:
# every stage writes to /tmp/res, which is tarred into $OUT/res.tar every 20 s and at the end, so
# a call stopped by its limit still brings back what had finished. The hand_reorient MPC demos
# come from experiments/results/2026-12-15b_h100/reorient_demos (collected only if missing).
#   MODE=a  the XLA:CPU option under this jaxlib; hand_reorient diffusion + BC ->
#           500-episode evaluations (launch/robots_gpu.sh), with the Push-T horizon grid beside
#           it unless GRID=0 (PAR runs at a time, GRID_T seconds)
#   MODE=g  the horizon grid alone (resumes from experiments/results/2026-12-14d_h100's 9 runs)
#   MODE=f  the flow-matching vs diffusion grid (experiments/grids/pusht_flow_short.json, 9 runs;
#           PAR at a time, GRID_T seconds)
#   MODE=d  the diffusion-steps and noise-schedule grid (experiments/grids/pusht_diffusion_short.json,
#           12 runs; PAR at a time, GRID_T seconds)
#   MODE=s  within BUDGET seconds: the option check, the one-GPU rows of launch.scaling (state
#           and image policies; measured 2026-12-15, BENCHMARKS.md), the MPC demos if missing
#   MODE=s BUDGET=330 bash launch/owed_gpu.sh       (needs .whl from ../shared/device/wheels.sh
#                                                    and data/pusht_200 carried)
# one wheel per distribution, the newest: a later wheels.sh run adds new releases (pyopengl 4.0.0
# beside 3.1.10 once) and pip refuses two versions of one package
wheels=$(ls .whl/*.whl | sort -V | awk -F/ '{split($NF, p, "-"); w[tolower(p[1])] = $0} END {for (k in w) print w[k]}')
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site $wheels || exit 1
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
mode=${MODE:-a}
T=${GRID_T:-540}
R=/tmp/res; mkdir -p $R
snap() { tar -C /tmp -cf $OUT/res.tmp res 2>/dev/null && mv $OUT/res.tmp $OUT/res.tar; }
# the reorientation MPC demos collected on an H100 on 2026-12-15 (seed 0, 40-step cap, 200 of 200
# solved) are kept in the repo, so a call spends its time on training instead of ~105 s collecting
demos=experiments/results/2026-12-15b_h100/reorient_demos
[ -f runs/hand_reorient/demos/meta.json ] || [ ! -f $demos/meta.json ] || { mkdir -p runs/hand_reorient; cp -r $demos runs/hand_reorient/demos; }
( while sleep 20; do snap; done ) >/dev/null 2>&1 &
snapper=$!
nvidia-smi --query-gpu=name,memory.total --format=csv > $R/gpu.txt 2>&1
python -c "import jax, jaxlib; print(jax.__version__, jaxlib.__version__, jax.devices())" > $R/versions.txt 2>&1
xla_check() {  # does this jaxlib take the XLA:CPU option of dpjax/xla_cpu.py?
  python -c "import jax, jax.numpy as jnp; from dpjax import xla_cpu; x = jax.device_put(jnp.ones(2), jax.devices('cpu')[0]); print(xla_cpu.OPTIONS, jax.jit(lambda x: x + 1, compiler_options=xla_cpu.OPTIONS)(x))" > $R/xla_cpu_check.txt 2>&1
  echo "rc=$?" >> $R/xla_cpu_check.txt
}
G=pusht_horizons_short; [ $mode = f ] && G=pusht_flow_short; [ $mode = d ] && G=pusht_diffusion_short
savegrid() {
  mkdir -p $R/grid
  python -m launch.grid status grids/$G > $R/grid/status.txt 2>&1
  python -m dpjax.report grids/$G > $R/grid/report.log 2>&1
  tar -C grids --exclude=checkpoints --exclude=best --exclude=jax_cache -cf - $G | tar -C $R/grid -xf -
}
grid() {
  [ -d grids/$G ] || [ $G != pusht_horizons_short ] || { mkdir -p grids; cp -r experiments/results/2026-12-14d_h100/grid_pusht_horizons_short grids/$G; }
  ( while sleep 60; do savegrid; done ) >/dev/null 2>&1 & local sg=$!
  timeout $1 python -m launch.grid launch experiments/grids/$G.json \
    --grid_dir=grids/$G --parallel=${PAR:-6} --devices=0 > $R/grid_launch_$mode.log 2>&1
  kill $sg; savegrid
}
if [ $mode = a ]; then
  xla_check
  gpid=""; [ "${GRID:-1}" = 1 ] && { grid $T & gpid=$!; }
  # demos collected here (none in the repo) come back as soon as they exist, so a cut call
  # still saves the collection
  wpid=""
  [ -f runs/hand_reorient/demos/meta.json ] || { ( until [ -f runs/hand_reorient/demos/meta.json ]; do sleep 5; done; sleep 3; cp -r runs/hand_reorient/demos $R/reorient_demos ) & wpid=$!; }
  REORIENT_COLLECT_FLAGS=--steps=40 PHYSICS=skip TASKS=hand_reorient MPC_EPISODES=0 STEPS=${RSTEPS:-5000} BC_STEPS=${RBC_STEPS:-4000} TIME_LIMIT=${RTL:-170} OUT=$R/robots timeout $((T+10)) bash launch/robots_gpu.sh > $R/robots.log 2>&1
  sleep 5; [ -n "$wpid" ] && kill $wpid 2>/dev/null; [ -n "$gpid" ] && wait $gpid
elif [ $mode = g ] || [ $mode = f ] || [ $mode = d ]; then
  grid $T
else
  # MODE=s: within BUDGET seconds of the start: the jaxlib check, the one-GPU scaling rows, then
  # the reorientation MPC demos with whatever time is left
  left() { echo $(( ${BUDGET:-330} - SECONDS - 12 )); }
  xla_check
  mkdir -p $R/scaling/image
  t=$(left); [ $t -gt 120 ] && t=120
  [ $t -gt 20 ] && timeout -k 10 $t python -m launch.scaling --flagfile=experiments/pusht_state.flags --dataset=data/pusht_200 --devices=1 --per_device_batch=256 --scaling_steps=1000 --out=/tmp/sc_state > $R/scaling/state.log 2>&1
  cp /tmp/sc_state/*.md /tmp/sc_state/*.json $R/scaling/ 2>/dev/null
  t=$(left); [ $t -gt 140 ] && t=140
  [ $t -gt 20 ] && timeout -k 10 $t python -m launch.scaling --flagfile=experiments/pusht_image.flags --dataset=data/pusht_200 --devices=1 --per_device_batch=64 --scaling_steps=600 --out=/tmp/sc_image > $R/scaling/image.log 2>&1
  cp /tmp/sc_image/*.md /tmp/sc_image/*.json $R/scaling/image/ 2>/dev/null
  t=$(left)
  if [ $t -gt 30 ] && [ ! -f runs/hand_reorient/demos/meta.json ]; then
    timeout -k 10 $t python -m dpjax.collect --env=hand_reorient --episodes=200 --batch=200 --seed=0 --steps=40 --out=runs/hand_reorient/demos > $R/reorient_collect.log 2>&1
    [ -f runs/hand_reorient/demos/meta.json ] && cp -r runs/hand_reorient/demos $R/reorient_demos
  fi
fi
kill $snapper 2>/dev/null; snap
cat $R/robots.log 2>/dev/null; cat $R/xla_cpu_check.txt 2>/dev/null
