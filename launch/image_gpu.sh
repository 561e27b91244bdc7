#!/usr/bin/env bash
# The frozen-encoder speed-up of issue 7 on one GPU: the Push-T image policy
# (experiments/pusht_image.flags) trained for SECONDS_EACH (120) seconds with its encoder trained,
# then as long with --freeze_encoder (features of the centre crops computed once and cached), one
# after the other with nothing else on the GPU, from the same 200 demos; then a 500-episode
# evaluation of the frozen run. Prints both training speeds (the steps/s of the last log window)
# and their ratio (steps/s over all logged windows after the first).
#   bash launch/image_gpu.sh [ROOT]         (ROOT default runs/image_gpu; OUT=dir for the logs)
# Add PRETRAINED=path/to/resnet18.npz to start both encoders from converted torchvision weights.
# FLAGS (a flagfile stem), DEMOS and EPISODES resize it, e.g. for a dry run on a CPU:
#   FLAGS=experiments/pusht_image_cpu DEMOS=20 EPISODES=8 SECONDS_EACH=30 bash launch/image_gpu.sh /tmp/img
set -euo pipefail
root=${1:-runs/image_gpu}
out=${OUT:-$root}
py=${PYTHON:-python}
secs=${SECONDS_EACH:-120}
flags=${FLAGS:-experiments/pusht_image}.flags
pre=${PRETRAINED:+--pretrained_encoder=$PRETRAINED}
export PYTHONUNBUFFERED=1
mkdir -p "$root" "$out"
DEMOS=${DEMOS:-200} OUT=$out bash "$(dirname "$0")/task_gpu.sh" pusht "$root" collect | tail -1
for run in trained frozen; do
  extra=""
  [ $run = frozen ] && extra=--freeze_encoder
  $py -m dpjax.train --flagfile="$flags" --dataset="$root/demos" \
    --workdir="$root/$run" --time_limit="$secs" --eval_env= --log_every=250 $pre $extra \
    > "$out/${run}_train.log" 2>&1 || { tail -20 "$out/${run}_train.log"; exit 1; }
done
rate() {  # steps/s over every logged window but the first (which holds the compilation):
  # total steps / total time, since a single window's rate swings +-30% on a GPU
  grep -o 'step [0-9]*/[0-9]* loss [0-9.e-]* [0-9.]* steps/s' "$out/$1_train.log" | tr '/' ' ' \
    | awk 'NR == 1 {prev = $2; next} {s += ($2 - prev) / $6; n += $2 - prev; prev = $2}
           END {if (s > 0) printf "%.2f", n / s; else print "nan"}'
}
t=$(rate trained); f=$(rate frozen)
echo "| encoder | train steps/s |"
echo "|---|---|"
echo "| trained | $t |"
echo "| frozen (cached features) | $f |"
echo "speed-up: $(python3 -c "print(round($f / $t, 2))")x"
$py -m dpjax.eval --checkpoint="$root/frozen/checkpoints" --env=pusht --episodes="${EPISODES:-500}" \
  --strip_episodes=0 --out="$root/frozen/eval" 2>&1 | grep -v -i warp | tee "$out/frozen_eval.log"
