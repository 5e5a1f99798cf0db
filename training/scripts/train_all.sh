#!/usr/bin/env bash
# Full training of the three models in the background (as run for models/MODEL_CARD.md).
# Usage: training/scripts/train_all.sh DATA_DIR [BUDGET_MIN]
#   DATA_DIR: a balanced + mirrored dataset (sim collect -> sim balance -> sim mirror)
#   BUDGET_MIN: wall-clock budget per model (default 60); the three run in parallel, 1 thread each.
# Logs: training/runs/<model>/nohup.log; results: training/runs/<model>/metrics.json;
# each run exports its model into models/ when it finishes.
set -euo pipefail
data="$1"; budget="${2:-60}"
here="$(cd "$(dirname "$0")/.." && pwd)"
B="$here/.venv/bin"
cd "$here"
mkdir -p runs
common=(--data "$data" --epochs 200 --time-budget-min "$budget" --threads 1 --no-progress
        --cache-dir runs/cache --export-dir ../models)
for m in pilotnet_modified pilotnet; do
  mkdir -p "runs/$m"
  lr=1e-3; [ "$m" = pilotnet ] && lr=5e-4
  nohup "$B/dualdrive-train-steering" --model "$m" --out "runs/$m" --lr "$lr" --patience 10 \
    "${common[@]}" > "runs/$m/nohup.log" 2>&1 &
  echo "$m: pid $!"
done
mkdir -p runs/detector
nohup "$B/dualdrive-train-detector" --out runs/detector --patience 10 --eval-every 3 \
  "${common[@]}" > runs/detector/nohup.log 2>&1 &
echo "detector: pid $!"
