#!/usr/bin/env bash
# All GPU benchmark tables of BENCHMARKS.md; every row is printed and saved (JSON under
# ${OUT:-bench_out}) as soon as it is measured, so a call cut short keeps what it measured.
#   bash launch/gpu_bench.sh            # the most important rows come first
set -uo pipefail
out=${OUT:-bench_out}
mkdir -p "$out"
py=${PYTHON:-python}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
$py -c "import jax; print('jax', jax.__version__, jax.devices())"
run() { $py -m dpjax.bench "$@" 2>&1 | grep --line-buffered '^|' | tee -a "$out/tables.md"; }
run --what=train,ddim --ddim_batches=1 --iters=20 --json="$out/nets_fp32.json"
run --what=env --batches=1024,8192 --iters=5 --json="$out/env.json"
run --what=train,ddim --conv_impls=xla,im2col --ddim_batches=1 --iters=20 --json="$out/nets_conv.json"
run --what=eval --episodes=500 --iters=3 --json="$out/eval.json"
run --what=data --json="$out/data.json"
run --what=train,ddim --dtypes=bfloat16 --ddim_batches=1,56 --iters=20 --json="$out/nets_bf16.json"
run --what=seeds --seeds=4,8 --down_dims=64,128 --batch=64 --iters=20 --json="$out/seeds.json"
