#!/usr/bin/env python3
"""Write models/MODEL_CARD.md from training/runs/*/metrics.json (run from the repo root).

Usage: training/.venv/bin/python training/scripts/write_model_card.py [--runs training/runs]
The prose holds what was measured when the shipped models were trained; the tables come from
the runs' metrics.json, so card and ONNX metadata agree.
"""
import argparse
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dualdrive_training.export import read_metadata  # noqa: E402
from dualdrive_training.report import detector_table, steering_table, summary_table  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--runs", type=Path, default=Path("training/runs"))
ap.add_argument("--models", type=Path, default=Path("models"))
ap.add_argument("--notes", type=Path, default=None, help="markdown appended (measurements)")
a = ap.parse_args()

runs = {}
for n in ("pilotnet", "pilotnet_modified", "detector"):
    f = a.runs / n / "metrics.json"
    if f.is_file():
        runs[n] = json.loads(f.read_text())
fig = a.models / "figures"
fig.mkdir(parents=True, exist_ok=True)
for n in runs:
    c = a.runs / n / "curves.png"
    if c.is_file():
        shutil.copy(c, fig / f"curves_{n}.png")
    lg = a.runs / n / "log.csv"
    if lg.is_file():
        shutil.copy(lg, fig / f"log_{n}.csv")

meta_ok = []
for n in ("pilotnet", "pilotnet_modified", "detector"):
    p = a.models / f"{n}.onnx"
    if p.is_file():
        m = read_metadata(p)
        meta_ok.append(f"| {n} | `{m.get('dualdrive.dataset_sha256', '')[:16]}…` | "
                       f"{'untrained' if 'untrained' in m.get('dualdrive.test_metrics', '') else 'trained'} |")

steer = {k: v for k, v in runs.items() if k != "detector"}
out = [Path(__file__).with_name("model_card_head.md").read_text()]
out.append("\n## Summary of the shipped files\n")
out.append(summary_table(runs, a.models))
out.append("\n\nWhat each `.onnx` carries (`dualdrive.dataset_sha256`, weights):\n")
out.append("| model | dataset sha256 | weights |\n|---|---|---|\n" + "\n".join(meta_ok))
if steer:
    anyr = next(iter(steer.values()))
    out.append("\n\n## Steering: test MSE / MAE per condition\n")
    out.append(f"Label column `{anyr.get('target')}`, on the held-out test drives of the balanced + "
               "mirrored dataset (the paper's protocol), best validation checkpoint.\n")
    out.append(steering_table(steer))
    out.append("\n\nConstant baseline (predicting the training mean) on the same test frames: " +
               ", ".join(f"{n}: MSE {m['test']['constant_baseline']['mse']:.4f} / "
                         f"MAE {m['test']['constant_baseline']['mae']:.4f}"
                         for n, m in steer.items() if 'constant_baseline' in m['test'])[:200] + ".\n")
if "detector" in runs and runs["detector"].get("test"):
    out.append("\n## Detector: test metrics\n")
    out.append(detector_table(runs["detector"]))
    out.append("\n")
if a.notes and a.notes.is_file():
    out.append("\n" + a.notes.read_text())
out.append("\n## Curves\n")
for n in runs:
    out.append(f"- {n}: ![{n}](figures/curves_{n}.png) (per-epoch log: `figures/log_{n}.csv`)")
for n in ("pilotnet", "pilotnet_modified"):
    if (fig / f"featuremaps_{n}.png").is_file():
        out.append(f"- feature maps of the second conv layer, {n}: "
                   f"![fm](figures/featuremaps_{n}.png)")
(a.models / "MODEL_CARD.md").write_text("\n".join(out) + "\n")
print("wrote", a.models / "MODEL_CARD.md")
