"""dualdrive-eval-detector: a detector ONNX file on a dataset's held-out drives, scored the way
brake-proc uses it.

The file's weights are read back into PyTorch (checked against onnxruntime by ``--init``'s
loader), run on the test split of ``--data`` (the trainers' split: by drive, seed 0), and scored
with the trainers' evaluation: mAP@0.5 per class, and the recall / precision of in-lane vehicles
within 40 m at each threshold in ``--thresholds``, by distance and by condition. Three ways of
reading the outputs are compared: per class (torchvision's SSD post-processing), merged vehicle
scores (brake-proc ``--class-scores merged``) and merged + second look (``--second-look on``:
the detector also runs on ``--second-look``'s window, magnified, and the boxes the full frame
supports are fused, ``--second-look-support``).

Example:
  dualdrive-eval-detector --model ../models/detector.onnx --data /work/data/sim-v5-bm \\
      --cache-dir runs/cache-det --out runs/eval-detector.json
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
import torch

from . import data as D
from .detection_data import load_targets
from .detector import (SECOND_LOOK, SECOND_LOOK_SUPPORT, DetectorConfig, MobileNetSSD,
                       add_second_look, crop_to_input, evaluate_detections, postprocess)
from .errors import CheckpointError
from .onnx_init import load_onnx_weights, onnx_input_hw
from .train_detector import to_det_input

log = logging.getLogger("dualdrive.eval_detector")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="dualdrive-eval-detector", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, type=Path, help="detector ONNX file (dualdrive export)")
    p.add_argument("--data", required=True, type=Path, help="dataset directory (sim collect)")
    p.add_argument("--cache-dir", type=Path, default=None, help="decoded-frame cache")
    p.add_argument("--second-look", type=str, default=",".join(map(str, SECOND_LOOK)),
                   metavar="X1,Y1,X2,Y2", help="brake-proc's --second-look window (normalised)")
    p.add_argument("--second-look-support", type=float, default=SECOND_LOOK_SUPPORT,
                   metavar="SCORE", help="brake-proc's --second-look-support (0 = every box joins)")
    p.add_argument("--thresholds", type=str, default="0.3,0.4,0.5,0.55,0.6,0.7",
                   help="comma list of score thresholds")
    p.add_argument("--test-fraction", type=float, default=15 / 80)
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    p.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    a = p.parse_args(argv)
    try:
        a.region = tuple(float(v) for v in a.second_look.split(","))
        a.score_thresholds = [float(v) for v in a.thresholds.split(",")]
    except ValueError as e:
        p.error(f"--second-look / --thresholds: {e}")
    if not 0 <= a.second_look_support <= 1:
        p.error(f"--second-look-support is {a.second_look_support}, expected a score in [0, 1]")
    x1, y1, x2, y2 = a.region if len(a.region) == 4 else (0, 0, 0, 0)
    if len(a.region) != 4 or not (0 <= x1 < x2 <= 1 and 0 <= y1 < y2 <= 1):
        p.error(f"--second-look is {a.second_look}, expected X1,Y1,X2,Y2 with "
                "0 <= x1 < x2 <= 1 and 0 <= y1 < y2 <= 1")
    return a


@torch.no_grad()
def detect_three_ways(model: MobileNetSSD, images: torch.Tensor, idx: np.ndarray,
                      region: tuple[float, float, float, float], batch: int = 128,
                      support_score: float = SECOND_LOOK_SUPPORT) -> dict[str, list[dict]]:
    """Per-class, merged and merged + second-look detections of ``images[idx]``."""
    out: dict[str, list[dict]] = {"per_class": [], "merged": [], "second_look": []}
    for s in range(0, len(idx), batch):
        x = images[idx[s:s + batch]].float().div_(255.0)
        hw = model.cfg.input_hw
        cls, reg = model(to_det_input(x, hw))
        out["per_class"].extend(postprocess(cls, reg, model.anchors, score_thresh=0.05))
        # Candidates down to the support score (0.05 floor, as the scoring's): the first look
        # keeps its weak boxes as support for the second look's.
        low = min(0.05, support_score) if support_score > 0 else 0.05
        candidates = postprocess(cls, reg, model.anchors, score_thresh=low, merged=True)
        merged = [{k: v[d["scores"] > 0.05] for k, v in d.items()} for d in candidates]
        out["merged"].extend(merged)
        zx, window = crop_to_input(x, region, size=hw)
        zcls, zreg = model(to_det_input(zx, hw))
        zoomed = postprocess(zcls, zreg, model.anchors, score_thresh=0.05, merged=True)
        out["second_look"].extend(
            add_second_look(d, z, window, support=c, support_score=support_score)
            for d, z, c in zip(merged, zoomed, candidates))
    return out


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if a.threads:
        torch.set_num_threads(a.threads)
    try:
        model = load_onnx_weights(MobileNetSSD(DetectorConfig(input_hw=onnx_input_hw(a.model))),
                                  a.model).eval()
    except CheckpointError as e:
        print(f"dualdrive-eval-detector: {e}", file=sys.stderr)
        return 2
    ds = D.load_dataset(a.data, cache_dir=a.cache_dir, show_progress=False)
    targets = load_targets(a.data, ds.frames, ds.width, ds.height)
    _, _, test = D.split_by_drive(ds.drives, ds.conditions, test_fraction=a.test_fraction,
                                  val_fraction=a.val_fraction, seed=0, ticks=ds.ticks)
    log.info("%s: %d test frames of %s", a.model, len(test), a.data)
    dets = detect_three_ways(model, ds.images, test, a.region,
                             support_score=a.second_look_support)
    gts = [targets[i] for i in test]
    conds = [str(ds.conditions[i]) for i in test]
    result: dict = {"model": str(a.model), "data": str(a.data), "test_frames": len(test),
                    "second_look_window": list(a.region),
                    "second_look_support": a.second_look_support}
    print("| reading | score | in-lane <= 40 m recall | precision there | 0-10 / 10-20 / 20-30 / "
          "30-40 m | mAP@0.5 |\n|---|---:|---:|---:|---|---:|")
    for way, lane in dets.items():
        rows = {}
        for t in a.score_thresholds:
            m = evaluate_detections(dets["per_class"], gts, score_thr=t, conditions=conds,
                                    lane_dets=lane)
            rows[f"{t:.2f}"] = {k: v for k, v in m.items() if k.startswith(("in_lane", "mAP", "AP"))}
            by = " / ".join(f"{v:.2f}" for v in m["in_lane_40m_recall_by_distance"].values())
            print(f"| {way} | {t:.2f} | {m['in_lane_40m_recall']:.3f} | "
                  f"{m['in_lane_40m_precision_there']:.3f} | {by} | {m['mAP@0.5']:.3f} |",
                  flush=True)
        result[way] = rows
    if a.out:
        a.out.write_text(json.dumps(result, indent=1) + "\n")
        log.info("wrote %s", a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
