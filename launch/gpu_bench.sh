#!/usr/bin/env bash
# All GPU benchmark tables of BENCHMARKS.md in one go; JSON rows under ${OUT:-bench_out}.
#   bash launch/gpu_bench.sh
set -uo pipefail
out=${OUT:-bench_out}
mkdir -p "$out"
py=${PYTHON:-python}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
$py -c "import jax, jaxlib; print('jax', jax.__version__, jax.devices())"
$py -m dpjax.bench --what=train,ddim --dtypes=float32,bfloat16 --conv_impls=auto,xla \
  --ddim_batches=1,56 --iters=20 --json="$out/nets.json" | grep '^|' | tail -9
$py -m dpjax.bench --what=data --json="$out/data.json" | grep '^|' | tail -1
$py -m dpjax.bench --what=env --batches=1024,8192 --iters=5 --json="$out/env.json" | grep '^|' | tail -2
$py -m dpjax.bench --what=eval --episodes=500 --iters=3 --json="$out/eval.json" | grep '^|' | tail -1
