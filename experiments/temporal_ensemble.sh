#!/usr/bin/env bash
# Receding horizon against ACT's temporal ensembling, on the checkpoints of one main job: every
# policy in ROOT (runs/<root>/<policy>) evaluated under each chunk-execution setting with the
# same --seed, so all settings see the same reset states (paired episodes). The main job's
# policies first:
#   python -m dpjax.main --flagfile=experiments/pusht_quickstart.flags \
#       --policies=diffusion,flow,bc --root=runs/qs_flow
#   bash experiments/temporal_ensemble.sh runs/qs_flow [EPISODES] [SETTINGS]
# SETTINGS: space-separated `n=K` (receding horizon, K actions per plan) and `m=C` (ensembling
# with coefficient C). Writes ROOT/<policy>/eval_<setting>/eval.json and a Markdown table
# ROOT/temporal_ensemble.md (about 25 minutes on 2 CPU cores for the defaults and 3 policies).
set -euo pipefail
root=${1:?usage: temporal_ensemble.sh ROOT [EPISODES] [SETTINGS]}
episodes=${2:-100}
settings=${3:-n=8 n=1 m=0.01 m=0.1 m=0.5 m=-0.1}
py=${PYTHON:-python}
for dir in "$root"/*/; do
  pol=$(basename "$dir")
  [ -d "$dir/checkpoints" ] || continue
  for s in $settings; do
    case $s in
      n=*) flag="--n_action=${s#n=}" ;;
      m=*) flag="--temporal_ensemble=${s#m=}" ;;
      *) echo "error: setting '$s' is neither n=K nor m=C" >&2; exit 1 ;;
    esac
    out="$dir/eval_${s/=/_}"
    [ -f "$out/eval.json" ] && { echo "skip $pol $s: $out/eval.json exists"; continue; }
    echo "== $pol $s"
    "$py" -m dpjax.eval --checkpoint="$dir" --episodes="$episodes" --strip_episodes=0 \
        --out="$out" $flag | tail -3
  done
done
"$py" - "$root" $settings > "$root/temporal_ensemble.md" <<'EOF'
import glob, json, os, sys
from dpjax import tables
root, settings = sys.argv[1], sys.argv[2:]
rows = []
for d in sorted(glob.glob(os.path.join(root, "*", ""))):
  for s in settings:
    f = os.path.join(d, "eval_" + s.replace("=", "_"), "eval.json")
    if os.path.exists(f):
      r = json.load(open(f))["summary"]
      rows.append(dict(r, policy=os.path.basename(os.path.dirname(d)), setting=s))
cols = [("policy", "policy"), ("setting", "setting"), ("mean_max_coverage", "mean max coverage"),
        ("success_rate", "success"), ("smoothness", "smoothness"), ("jerk", "jerk"),
        ("run_s", "eval s")]
print(tables.markdown(rows, cols, drop_empty=True))
EOF
cat "$root/temporal_ensemble.md"
