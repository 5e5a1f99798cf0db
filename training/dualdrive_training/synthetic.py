"""A tiny dataset in the contract format (docs/interfaces.md), for tests and CI smoke runs.

The frames are crude but learnable: the lane marks shift with the steering label, and each
frame carries 0-2 rectangular "vehicles" with COCO boxes in detections.json.
"""
from __future__ import annotations

import argparse
import csv
import itertools
import json
import sys
from pathlib import Path

import numpy as np

from .data import LABEL_COLUMNS

CONDITIONS = list(itertools.product(("highway", "city"), ("day", "night"), ("sunny", "rain")))


def make_tiny_dataset(root: str | Path, *, drives_per_condition: int = 2, frames_per_drive: int = 6,
                      width: int = 160, height: int = 120, seed: int = 0, rgb: bool = False) -> Path:
    from PIL import Image

    root = Path(root)
    (root / "frames").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    rows, images, anns = [], [], []
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    horizon = int(height * 0.45)
    fid = 0
    drives = []
    for ci, (road, tod, weather) in enumerate(CONDITIONS):
        if tod == "night" and weather == "sunny":
            weather = "clear"
        for d in range(drives_per_condition):
            drive = f"d{ci:02d}{d:02d}"
            drives.append(drive)
            base = 190 if tod == "day" else 60
            for t in range(frames_per_drive):
                s = float(np.clip(rng.normal(0, 0.4), -1, 1))
                img = np.where(yy < horizon, base, base * 0.5).astype(np.float32)
                tt = np.clip((yy - horizon) / (height - horizon), 0, 1)
                centre = width / 2 - s * 40 * (1 - tt)
                for off in (-1, 1):
                    mark = np.abs(xx - (centre + off * (6 + 60 * tt))) < (1 + 2 * tt)
                    img = np.where(mark & (yy > horizon), 250, img)
                if weather == "rain":
                    img += rng.normal(0, 12, img.shape)
                name = f"frames/{fid:06d}.png"
                for _ in range(int(rng.integers(0, 3))):
                    bw = float(rng.uniform(8, 40))
                    bh = bw * float(rng.uniform(0.6, 1.0))
                    bx = float(rng.uniform(0, width - bw))
                    by = float(rng.uniform(horizon - bh / 2, height - bh))
                    cat = int(rng.integers(1, 3))
                    img[int(by):int(by + bh), int(bx):int(bx + bw)] = 20 if cat == 1 else 120
                    anns.append({"id": len(anns) + 1, "image_id": fid, "category_id": cat,
                                 "bbox": [bx, by, bw, bh], "area": bw * bh, "iscrowd": 0,
                                 "distance_m": float(400.0 / bw),
                                 "in_ego_lane": bool(abs(bx + bw / 2 - width / 2) < 30),
                                 "vehicle_id": int(rng.integers(0, 100))})
                arr = np.clip(img, 0, 255).astype(np.uint8)
                if rgb:
                    Image.fromarray(np.stack([arr] * 3, -1), "RGB").save(root / name)
                else:
                    Image.fromarray(arr, "L").save(root / name)
                images.append({"id": fid, "file_name": name, "width": width, "height": height})
                rows.append({"frame": name, "drive": drive, "tick": t, "time_s": t / 10,
                             "steering": f"{s:.5f}", "expert_steering": f"{s:.5f}",
                             "speed_mps": 20.0, "lateral_offset_m": 0.0, "heading_error_rad": 0.0,
                             "curvature_1pm": 0.0, "road": road, "time_of_day": tod,
                             "weather": weather, "seed": seed})
                fid += 1
    with open(root / "labels.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=LABEL_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    (root / "detections.json").write_text(json.dumps({
        "images": images, "annotations": anns,
        "categories": [{"id": 1, "name": "car"}, {"id": 2, "name": "truck"}]}))
    (root / "dataset.json").write_text(json.dumps({
        "format": "dualdrive-dataset", "version": 1, "width": width, "height": height,
        "pixel_format": "rgb8" if rgb else "gray8", "fps": 10, "frames": fid,
        "drives": drives}))
    return root


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dualdrive-make-tiny-dataset",
                                description="Write a tiny synthetic dataset in the dualdrive "
                                            "format (for smoke tests).")
    p.add_argument("out", type=Path, help="directory to create")
    p.add_argument("--drives-per-condition", type=int, default=2)
    p.add_argument("--frames-per-drive", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    make_tiny_dataset(a.out, drives_per_condition=a.drives_per_condition,
                      frames_per_drive=a.frames_per_drive, seed=a.seed)
    print(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
