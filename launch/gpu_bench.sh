#!/usr/bin/env bash
# All GPU benchmark tables of BENCHMARKS.md; every row is printed and saved (JSON under
# ${OUT:-bench_out}) as soon as it is measured, so a call cut short keeps what it measured.
# Rows not yet measured on a GPU come first (see BENCHMARKS.md, "Still not measured").
#   bash launch/gpu_bench.sh
set -uo pipefail
out=${OUT:-bench_out}
mkdir -p "$out"
py=${PYTHON:-python}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
$py -c "import jax; print('jax', jax.__version__, jax.devices())"
run() { $py -m dpjax.bench "$@" 2>&1 | grep --line-buffered '^|' | tee -a "$out/tables.md"; }
# the train loop against its bare step, profiled (the loop's extra ~3 ms/step on the H100 is
# unexplained): only the two Perfetto traces come back, not the run's checkpoint or xplane files
if [ -d data/pusht_200 ]; then
  run --what=loop --iters=20 --loop_dataset=data/pusht_200 --profile_dir=/tmp/bench_profiles \
    --json="$out/loop.json"
  for d in loop_run/profile bare_step bare_step_kept_metrics; do
    f=$(find /tmp/bench_profiles/$d -name perfetto_trace.json.gz | head -1)
    [ -n "$f" ] && cp "$f" "$out/perfetto_${d%%/*}.json.gz"
  done
fi
run --what=seeds --seeds=4,8 --down_dims=64,128 --batch=64 --iters=20 --json="$out/seeds.json"
# the backend-aware conv default (expected: the measured lax.conv train / im2col DDIM rows),
# with pipelined_ms (steps dispatched back to back, as the train loop runs them)
run --what=train,ddim --ddim_batches=1 --iters=20 --json="$out/nets_fp32.json"
run --what=eval --episodes=500 --iters=3 --json="$out/eval.json"
for env in hand_relocate hand_reorient arm_block_push arm_pick_place; do
  run --what=env --env=$env --batches=1024,8192 --env_steps=20 --iters=3 --json="$out/env_$env.json"
done
run --what=data --json="$out/data.json"
run --what=env --batches=1024,8192 --iters=5 --json="$out/env_pusht.json"
run --what=train,ddim --dtypes=bfloat16 --ddim_batches=1,56 --iters=20 --json="$out/nets_bf16.json"
