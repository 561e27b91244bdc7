#!/usr/bin/env bash
# The Push-T state benchmark on one GPU (launch/task_gpu.sh for pusht): 200 expert demos ->
# diffusion policy and BC baseline (reference-sized U-Net) -> 500-episode batched evaluations.
#   bash launch/pusht_gpu.sh [ROOT] [STAGE...]      stages: env collect dp dp_eval bc bc_eval
# Each training run stops (after a checkpoint) at TIME_LIMIT seconds, default 1500 (25 min);
# rerunning resumes it. The 2026-12-14 H100 result (BENCHMARKS.md) used 300 s.
TIME_LIMIT=${TIME_LIMIT:-1500} exec bash "$(dirname "$0")/task_gpu.sh" pusht "${1:-runs/pusht_gpu}" "${@:2}"
