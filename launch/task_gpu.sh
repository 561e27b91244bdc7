#!/usr/bin/env bash
# One task's GPU benchmark: physics steps/s, expert demos, a diffusion policy and the BC baseline
# trained from the same demos, and a batched evaluation of each. Every stage resumes: rerun with
# the same ROOT after a preemption and it continues where it stopped. Logs, tables and eval.json
# files are copied to ${OUT:-ROOT}.
#   bash launch/task_gpu.sh ENV [ROOT] [STAGE...]   stages: env collect dp dp_eval bc bc_eval
#   bash launch/task_gpu.sh arm_block_push runs/arm_push       (all stages)
# Settings (environment variables):
#   FLAGS       flagfile stem: FLAGS.flags (diffusion) and FLAGS_bc.flags (default
#               experiments/${ENV}_state)
#   DEMOS       expert episodes to keep (200); collected in one batch of that size
#   COLLECT_FLAGS extra dpjax.collect flags, e.g. --steps=80 (a step cap: the hand_reorient MPC
#               simulates 512 candidate steps per control step, and its demos end at success)
#   TIME_LIMIT  seconds per training run (300): it stops there with a checkpoint
#   STEPS       --num_steps (default: the flagfile's); the cosine schedule ends there, so set it
#               to what TIME_LIMIT allows for a finished schedule
#   EPISODES    evaluation episodes (500), all in one batch
#   TRAIN_FLAGS extra flags for both trainings; BC_FLAGS extra flags for the BC one
set -euo pipefail
env_name=${1:?usage: task_gpu.sh ENV [ROOT] [STAGE...]}
root=${2:-runs/${env_name}_gpu}
shift 2 || shift $#
stages=${*:-env collect dp dp_eval bc bc_eval}
py=${PYTHON:-python}
out=${OUT:-$root}
flags=${FLAGS:-experiments/${env_name}_state}
steps=${STEPS:+--num_steps=$STEPS}
export PYTHONUNBUFFERED=1
mkdir -p "$root" "$out"
for stage in $stages; do
  echo "== $env_name: $stage ($(date -u +%H:%M:%S))"
  case $stage in
    env)
      $py -m dpjax.bench --what=env --env="$env_name" --batches=1024,8192 --env_steps=20 --iters=3 \
        --json="$out/env.json" 2>&1 | grep '^|' | tee "$out/env.md" ;;
    collect)
      [ -f "$root/demos/meta.json" ] || $py -m dpjax.collect --env="$env_name" \
        --episodes="${DEMOS:-200}" --batch="${DEMOS:-200}" --seed=0 --out="$root/demos" ${COLLECT_FLAGS:-} 2>&1 \
        | grep -v warp | tee "$out/collect.log"
      cp "$root/demos/meta.json" "$out/demos_meta.json" ;;
    dp|bc)
      f=$flags.flags
      [ $stage = bc ] && f=${flags}_bc.flags
      extra=${TRAIN_FLAGS:-}
      [ $stage = bc ] && extra="$extra ${BC_FLAGS:-}"
      $py -m dpjax.train --flagfile="$f" --dataset="$root/demos" --workdir="$root/$stage" \
        --time_limit="${TIME_LIMIT:-300}" --eval_env= $steps $extra > "$out/${stage}_train.log" 2>&1 \
        || { tail -20 "$out/${stage}_train.log"; exit 1; }
      grep -v warp "$out/${stage}_train.log" | tail -3 ;;
    dp_eval|bc_eval)
      run=${stage%_eval}
      $py -m dpjax.eval --checkpoint="$root/$run/checkpoints" --env="$env_name" \
        --episodes="${EPISODES:-500}" --strip_episodes=0 --out="$root/$run/eval" 2>&1 \
        | grep -v warp | tee "$out/${run}_eval.log"
      cp "$root/$run/eval/eval.json" "$out/${run}_eval.json" ;;
    *) echo "unknown stage $stage" >&2; exit 2 ;;
  esac
done
