"""dualdrive-report: markdown tables (for models/MODEL_CARD.md) from runs/*/metrics.json."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

PAPER = {"pilotnet": (0.0205, 0.1035), "pilotnet_modified": (0.0196, 0.1004)}
PAPER_MB = {"pilotnet": 9.48, "pilotnet_modified": 3.66}


def steering_table(runs: dict[str, dict]) -> str:
    conds = sorted({c for m in runs.values() for c in m["test"].get("per_condition", {})})
    names = list(runs)
    head = "| condition | n | " + " | ".join(f"{n} MSE | {n} MAE" for n in names) + " |"
    sep = "|---|---:|" + "---:|---:|" * len(names)
    lines = [head, sep]
    for c in conds:
        n = next(m["test"]["per_condition"][c]["n"] for m in runs.values()
                 if c in m["test"]["per_condition"])
        cells = []
        for name in names:
            pc = runs[name]["test"]["per_condition"].get(c)
            cells.append(f"{pc['mse']:.4f} | {pc['mae']:.4f}" if pc else "- | -")
        lines.append(f"| {c} | {n} | " + " | ".join(cells) + " |")
    tot_n = next(iter(runs.values()))["test"]["n"]
    lines.append(f"| **all test drives** | {tot_n} | " + " | ".join(
        f"**{runs[n]['test']['mse']:.4f}** | **{runs[n]['test']['mae']:.4f}**" for n in names)
        + " |")
    lines.append("| paper | 15000 | " + " | ".join(
        f"{PAPER[n][0]} | {PAPER[n][1]}" if n in PAPER else "- | -" for n in names) + " |")
    return "\n".join(lines)


def summary_table(runs: dict[str, dict], models_dir: Path) -> str:
    lines = ["| model | parameters | ONNX size | paper size | epochs | stopped | train time | "
             "mean epoch | frames train/val/test |", "|---|---:|---:|---:|---:|---|---:|---:|---|"]
    for name, m in runs.items():
        p = models_dir / f"{name}.onnx"
        size = f"{p.stat().st_size / 1e6:.2f} MB" if p.is_file() else "-"
        fr = m["frames"]
        lines.append(
            f"| {name} | {m['parameters']:,} | {size} | {PAPER_MB.get(name, '-')}"
            f"{' MB' if name in PAPER_MB else ''} | {m['epochs_run']} | {m['stopped']} | "
            f"{m['train_time_s'] / 60:.1f} min | {(m['mean_epoch_s'] or 0):.0f} s | "
            f"{fr['train']}/{fr['val']}/{fr['test']} |")
    return "\n".join(lines)


def detector_table(m: dict) -> str:
    t = m["test"]
    lines = ["| metric | value |", "|---|---:|",
             f"| mAP@0.5 (car, truck) | {t['mAP@0.5']:.4f} |"]
    for k, v in t["AP@0.5"].items():
        lines.append(f"| AP@0.5 {k} | {v if v is None else round(v, 4)} |")
    lines.append(f"| in-lane vehicles <= 40 m (test GT boxes) | {t['in_lane_40m_gt']} |")
    for thr, r in t.get("at_thresholds", {}).items():
        there = r.get("in_lane_40m_precision_there")
        if there is None:
            lines.append(f"| score >= {thr}: in-lane <= 40 m recall / precision | "
                         f"{r['in_lane_40m_recall']:.3f} / {r['in_lane_40m_precision']:.3f} |")
        else:
            lines.append(f"| score >= {thr}: in-lane <= 40 m recall / precision there / "
                         f"precision (whole image's misses) | {r['in_lane_40m_recall']:.3f} / "
                         f"{there:.3f} / {r['in_lane_40m_precision']:.3f} |")
        by_distance = r.get("in_lane_40m_recall_by_distance")
        if by_distance:
            cells = ", ".join(f"{k} {v:.2f}" for k, v in by_distance.items())
            lines.append(f"| score >= {thr}: recall by distance | {cells} |")
    by_cond = t.get("in_lane_40m_recall_by_condition")
    if by_cond:
        cells = ", ".join(f"{c} {v['recall']:.2f} (n={v['n']})" for c, v in by_cond.items())
        lines.append(f"| score >= {t.get('score_threshold', 0.5)}: recall by condition | {cells} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dualdrive-report", description=__doc__)
    p.add_argument("--runs", type=Path, default=Path("runs"), help="runs directory")
    p.add_argument("--models-dir", type=Path, default=Path("models"))
    a = p.parse_args(argv)
    steer = {}
    for n in ("pilotnet", "pilotnet_modified"):
        f = a.runs / n / "metrics.json"
        if f.is_file():
            steer[n] = json.loads(f.read_text())
    allruns = dict(steer)
    det = a.runs / "detector" / "metrics.json"
    if det.is_file():
        allruns["detector"] = json.loads(det.read_text())
    if allruns:
        print(summary_table(allruns, a.models_dir), "\n")
    if steer:
        print(steering_table(steer), "\n")
    if "detector" in allruns and allruns["detector"].get("test"):
        print(detector_table(allruns["detector"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
