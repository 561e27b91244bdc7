#!/usr/bin/env bash
# The arm and hand results of BENCHMARKS.md in one call of under 10 minutes on one GPU:
#   1. physics steps/s of hand_relocate and arm_block_push at batch 1,024 and 8,192, alone on
#      the GPU (these are the only throughput figures of this script);
#   2. then, side by side: for each of hand_relocate, arm_block_push and arm_pick_place, 200
#      expert demos -> diffusion policy and BC baseline trained at the same time from them ->
#      both evaluated on 500 episodes (launch/task_gpu.sh stages), and the hand_reorient MPC
#      expert on 16 episodes (its success rate).
#   bash launch/robots_gpu.sh                       (OUT=dir for the results, default runs/robots)
# Up to seven processes share the GPU: their compilations overlap on the host's cores and no
# single one fills the GPU. Training runs a fixed STEPS (the cosine schedule ends there; BC:
# BC_STEPS) under a TIME_LIMIT cap, so the policies do not depend on how fast the card is.
# PHYSICS=last moves step 1 after step 2, PHYSICS=skip leaves it out. TASKS may include
# hand_reorient (its demos come from the MPC expert); MPC_EPISODES=0 skips the 16-episode MPC run.
#   PHYSICS=skip TASKS="arm_block_push hand_relocate hand_reorient" MPC_EPISODES=0 \
#     STEPS=12000 BC_STEPS=8000 TIME_LIMIT=330 bash launch/robots_gpu.sh
set -uo pipefail
out=${OUT:-runs/robots}
py=${PYTHON:-python}
tasks=${TASKS:-hand_relocate arm_block_push arm_pick_place}
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export STEPS=${STEPS:-4000} TIME_LIMIT=${TIME_LIMIT:-170} DEMOS=${DEMOS:-200} EPISODES=${EPISODES:-500}
export BC_FLAGS="--num_steps=${BC_STEPS:-2500}"
stage() {  # task stage: one launch/task_gpu.sh stage, its log in OUT/task/stage.log
  # hand_reorient's MPC demos end at success (~14 steps on average, 16 of 16 measured): a cap of
  # 80 control steps instead of 200 saves 60% of its collection.
  local cf=""
  [ "$1" = hand_reorient ] && cf=${REORIENT_COLLECT_FLAGS:---steps=80}
  COLLECT_FLAGS=$cf OUT="$out/$1" bash launch/task_gpu.sh "$1" "runs/$1" "$2" > "$out/$1/$2.log" 2>&1
  echo "$1 $2: exit $? ($(date -u +%H:%M:%S))"
}
task() {
  stage "$1" collect || return
  stage "$1" dp & stage "$1" bc & wait
  stage "$1" dp_eval & stage "$1" bc_eval & wait
}
physics() {
  for t in hand_relocate arm_block_push; do
    mkdir -p "$out/$t"
    timeout "${ENV_TIMEOUT:-100}" $py -m dpjax.bench --what=env --env=$t --batches=1024,8192 \
      --env_steps=20 --iters=2 --json="$out/$t/env.json" 2>&1 | grep '^|' | tee "$out/$t/env.md"
  done
}
# PHYSICS=last: the physics rows after the pipelines (still alone on the GPU), so a call cut short
# loses them rather than the policies.
[ "${PHYSICS:-first}" = first ] && physics
for t in $tasks; do mkdir -p "$out/$t"; task "$t" & done
mpc=${MPC_EPISODES:-16}
if [ "$mpc" -gt 0 ]; then
  mkdir -p "$out/hand_reorient_mpc"
  timeout "${MPC_TIMEOUT:-300}" $py -m dpjax.collect --env=hand_reorient --episodes=$mpc \
    --batch=$mpc --keep_failures --out=runs/hand_reorient_mpc$mpc 2>&1 | grep -v -i warp \
    > "$out/hand_reorient_mpc/collect.log"
  echo "hand_reorient mpc: $(tail -2 "$out/hand_reorient_mpc/collect.log" | head -1)"
  cp runs/hand_reorient_mpc$mpc/meta.json "$out/hand_reorient_mpc/meta.json" 2>/dev/null
fi
wait
[ "${PHYSICS:-first}" = last ] && physics
for f in "$out"/*/*_eval.log; do echo "== $f"; grep '^|\|mode_shares' "$f"; done
