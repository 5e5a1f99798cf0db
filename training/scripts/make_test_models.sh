#!/usr/bin/env bash
# Regenerate models/*.onnx with untrained (seeded) weights + models/fixtures/ (for Rust tests).
# Usage: training/scripts/make_test_models.sh [MODELS_DIR]   (default: <repo>/models)
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
py="$here/.venv/bin/python"
[ -x "$py" ] || py=python3
cd "$here/.."
PYTHONPATH="$here${PYTHONPATH:+:$PYTHONPATH}" exec "$py" -m dualdrive_training.make_test_models \
  --models-dir "${1:-models}"
