#!/usr/bin/env bash
# The hand relocate benchmark on one GPU: physics steps/s at batch 1,024 and 8,192, 200 expert
# demos -> diffusion policy and BC baseline (reference-sized U-Net) -> 500-episode evaluations.
# Everything is written under ${OUT:-ROOT}; each training run stops after TIME_LIMIT s (default
# 300) with a checkpoint, and rerunning with the same ROOT resumes every stage.
#   bash launch/hand_gpu.sh [ROOT]
set -euo pipefail
root=${1:-runs/hand_gpu}
out=${OUT:-$root}
py=${PYTHON:-python}
mkdir -p "$root" "$out"
$py -m dpjax.bench --what=env --env=hand_relocate --batches=1024,8192 --env_steps=20 --iters=3 \
  --json="$out/hand_env.json" 2>&1 | grep '^|' | tee "$out/hand_env.md"
[ -f "$root/demos/meta.json" ] || $py -m dpjax.collect --env=hand_relocate --episodes=200 \
  --batch=200 --seed=0 --out="$root/demos" 2>&1 | tail -2 | tee "$out/collect.log"
for policy in diffusion bc; do
  flags=experiments/hand_relocate_state.flags
  [ $policy = bc ] && flags=experiments/hand_relocate_state_bc.flags
  $py -m dpjax.train --flagfile=$flags --dataset="$root/demos" --workdir="$root/$policy" \
    --num_steps=50000 --time_limit="${TIME_LIMIT:-300}" --ckpt_every=5000 --val_every=5000 \
    --log_every=1000 --eval_env= > "$out/${policy}_train.log" 2>&1
  tail -2 "$out/${policy}_train.log"
  $py -m dpjax.eval --checkpoint="$root/$policy/checkpoints" --env=hand_relocate --episodes=500 \
    --strip_episodes=0 --out="$out/${policy}_eval" 2>&1 | grep -v warp | tail -4
done
