#!/usr/bin/env bash
# The Push-T state benchmark on one GPU: 200 expert demos -> diffusion policy and BC baseline
# (reference-sized U-Net) -> 500-episode batched evaluation of each. Every stage resumes: rerun the
# script with the same ROOT after a preemption and it continues where it stopped.
#   bash launch/pusht_gpu.sh [ROOT] [STAGE...]      stages: collect dp dp_eval bc bc_eval
# Extra training flags can be passed in TRAIN_FLAGS, e.g. TRAIN_FLAGS="--num_steps=20000".
# Each training run stops (after a checkpoint) at TIME_LIMIT seconds, default 1500 (25 min);
# rerunning resumes it. The 2026-12-14 H100 result (BENCHMARKS.md) used 300 s.
set -euo pipefail
root=${1:-runs/pusht_gpu}
shift || true
stages=${*:-collect dp dp_eval bc bc_eval}
py=${PYTHON:-python}
mkdir -p "$root"
for stage in $stages; do
  case $stage in
    collect)
      [ -f "$root/demos/meta.json" ] || $py -m dpjax.collect --env=pusht --episodes=200 --batch=200 \
        --seed=0 --out="$root/demos" ;;
    dp)
      $py -m dpjax.train --flagfile=experiments/pusht_state.flags --dataset="$root/demos" \
        --workdir="$root/diffusion" --time_limit="${TIME_LIMIT:-1500}" ${TRAIN_FLAGS:-} ;;
    bc)
      $py -m dpjax.train --flagfile=experiments/pusht_state_bc.flags --dataset="$root/demos" \
        --workdir="$root/bc" --time_limit="${TIME_LIMIT:-1500}" ${TRAIN_FLAGS:-} ${BC_FLAGS:-} ;;
    dp_eval)
      $py -m dpjax.eval --checkpoint="$root/diffusion/checkpoints" --env=pusht --episodes=500 \
        --out="$root/diffusion/eval500" ;;
    bc_eval)
      $py -m dpjax.eval --checkpoint="$root/bc/checkpoints" --env=pusht --episodes=500 --out="$root/bc/eval500" ;;
    *) echo "unknown stage $stage" >&2; exit 2 ;;
  esac
done
