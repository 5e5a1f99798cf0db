#!/usr/bin/env bash
# The two steering runs of models/MODEL_CARD.md (in the background, 1 thread each).
# Usage: training/scripts/train_steering_both.sh DATA_DIR [BUDGET_MIN]
set -euo pipefail
data="$1"; budget="${2:-60}"
here="$(cd "$(dirname "$0")/.." && pwd)"
cd "$here"
for m in pilotnet_modified pilotnet; do
  mkdir -p "runs/$m"
  lr=1e-3; [ "$m" = pilotnet ] && lr=5e-4
  nohup .venv/bin/dualdrive-train-steering --data "$data" --model "$m" --out "runs/$m" \
    --lr "$lr" --patience 10 --epochs 200 --time-budget-min "$budget" --threads 1 \
    --no-progress --cache-dir runs/cache --export-dir ../models > "runs/$m/nohup.log" 2>&1 &
  echo "$m: pid $!"
done
