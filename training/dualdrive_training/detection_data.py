"""COCO boxes from a dataset's detections.json, aligned with the frames of load_dataset()."""
from __future__ import annotations

import json
from pathlib import Path

import torch

from .detector import CLASSES
from .errors import DatasetError


def load_targets(root: Path, frames: list[str], width: int, height: int,
                 min_box_px: float = 2.0) -> list[dict]:
    """One dict per frame: boxes [n,4] xyxy normalised, labels [n], in_lane [n], distance [n].

    Boxes smaller than ``min_box_px`` in either side are dropped (they cannot be learnt at this
    resolution); frames without an entry in detections.json have no vehicles.
    """
    path = Path(root) / "detections.json"
    if not path.is_file():
        raise DatasetError(path, "detections.json is missing (needed to train the detector)")
    try:
        coco = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(path, f"invalid JSON ({e})") from e
    for key in ("images", "annotations", "categories"):
        if key not in coco:
            raise DatasetError(path, "missing COCO section", field=key,
                               expected="images, annotations, categories", found=sorted(coco))
    cat_to_cls = {}
    for c in coco["categories"]:
        if c.get("name") not in CLASSES[1:]:
            raise DatasetError(path, "unknown category", field="categories[].name",
                               expected="|".join(CLASSES[1:]), found=c.get("name"))
        cat_to_cls[c["id"]] = CLASSES.index(c["name"])
    img_to_frame = {}
    for im in coco["images"]:
        img_to_frame[im["id"]] = im["file_name"]
        if (im.get("width"), im.get("height")) != (width, height):
            raise DatasetError(path, f"image {im.get('file_name')} has another size",
                               field="images[].width/height", expected=f"{width}x{height}",
                               found=f"{im.get('width')}x{im.get('height')}")
    per_frame: dict[str, list[dict]] = {}
    for a in coco["annotations"]:
        fn = img_to_frame.get(a["image_id"])
        if fn is None:
            raise DatasetError(path, "annotation refers to a missing image",
                               field="annotations[].image_id", found=a["image_id"])
        per_frame.setdefault(fn, []).append(a)
    out = []
    scale = torch.tensor([width, height, width, height], dtype=torch.float32)
    for fn in frames:
        boxes, labels, lane, dist = [], [], [], []
        for a in per_frame.get(fn, []):
            x, y, w, h = (float(v) for v in a["bbox"])
            x0, y0 = max(0.0, x), max(0.0, y)
            x1, y1 = min(float(width), x + w), min(float(height), y + h)
            if x1 - x0 < min_box_px or y1 - y0 < min_box_px:
                continue
            if a["category_id"] not in cat_to_cls:
                raise DatasetError(path, "annotation with unknown category",
                                   field="annotations[].category_id",
                                   expected=sorted(cat_to_cls), found=a["category_id"])
            boxes.append([x0, y0, x1, y1])
            labels.append(cat_to_cls[a["category_id"]])
            lane.append(bool(a.get("in_ego_lane", False)))
            dist.append(float(a.get("distance_m", float("inf"))))
        out.append({
            "boxes": (torch.tensor(boxes, dtype=torch.float32) / scale) if boxes
            else torch.zeros(0, 4),
            "labels": torch.tensor(labels, dtype=torch.long),
            "in_lane": torch.tensor(lane, dtype=torch.bool),
            "distance": torch.tensor(dist, dtype=torch.float32),
        })
    return out


def augment_detection(x01: torch.Tensor, targets: list[dict], *, p: float = 0.5,
                      generator: torch.Generator | None = None,
                      zoom: tuple[float, float] = (1.0, 1.3),
                      brightness: tuple[float, float] = (0.5, 1.5),
                      window: tuple[float, float, float, float] | None = None,
                      window_share: float = 0.0,
                      window_jitter: float = 0.03,
                      ) -> tuple[torch.Tensor, list[dict]]:
    """Per sample with probability p: zoom about a random centre, horizontal flip (p=0.5),
    brightness. Boxes follow the geometry; boxes mostly outside the frame are dropped.

    With ``window`` (x0, y0, x1, y1, normalised) and ``window_share`` > 0, that share of the
    samples instead shows ``window`` magnified to the whole input - brake-proc's second look -
    with its size and centre jittered by up to ``window_jitter`` (relative), then flip and
    brightness as above: the detector then learns the magnified view's cars and its
    non-cars (the wet road patches it otherwise reads as cars there)."""
    import torch.nn.functional as F

    g = generator
    b = x01.shape[0]
    if window is not None and window_share > 0:
        wx0, wy0, wx1, wy1 = window
        if not (0 <= wx0 < wx1 <= 1 and 0 <= wy0 < wy1 <= 1):
            raise ValueError(f"window {window} is not x0 < x1, y0 < y1 inside [0, 1]")
        in_window = torch.rand(b, generator=g) < window_share
    else:
        in_window = torch.zeros(b, dtype=torch.bool)
    idx = torch.nonzero((torch.rand(b, generator=g) < p) | in_window).flatten()
    if len(idx) == 0:
        return x01, targets
    n = len(idx)
    z = torch.empty(n).uniform_(*zoom, generator=g)
    zx, zy = z.clone(), z.clone()
    half_x, half_y = 0.5 / zx, 0.5 / zy
    cx = half_x + torch.rand(n, generator=g) * (1 - 2 * half_x)   # zoom window centre, inside
    cy = half_y + torch.rand(n, generator=g) * (1 - 2 * half_y)
    win = in_window[idx]
    if win.any():
        m = int(win.sum())
        jit = lambda: (torch.rand(m, generator=g) * 2 - 1) * window_jitter  # noqa: E731
        size = 1 + jit()
        wx, wy = (wx1 - wx0) * size, (wy1 - wy0) * size
        zx[win], zy[win] = 1 / wx.clamp(max=1.0), 1 / wy.clamp(max=1.0)
        hx, hy = 0.5 / zx[win], 0.5 / zy[win]
        cx[win] = torch.maximum(hx, torch.minimum(1 - hx, (wx0 + wx1) / 2 + jit() * wx))
        cy[win] = torch.maximum(hy, torch.minimum(1 - hy, (wy0 + wy1) / 2 + jit() * wy))
    flip = torch.rand(n, generator=g) < 0.5
    br = torch.empty(n).uniform_(*brightness, generator=g)
    # grid_sample: input coord = theta @ output coord, coords in [-1, 1]
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0] = torch.where(flip, -1.0, 1.0) / zx
    theta[:, 0, 2] = (cx - 0.5) * 2
    theta[:, 1, 1] = 1.0 / zy
    theta[:, 1, 2] = (cy - 0.5) * 2
    xs = x01[idx].contiguous()
    grid = F.affine_grid(theta, list(xs.shape), align_corners=False)
    xs = F.grid_sample(xs, grid, mode="bilinear", padding_mode="border", align_corners=False)
    x01 = x01.clone()
    x01[idx] = (xs * br.view(n, 1, 1, 1)).clamp_(0.0, 1.0)
    h, w = x01.shape[2], x01.shape[3]
    targets = list(targets)
    for k, i in enumerate(idx.tolist()):
        t = targets[i]
        boxes = t["boxes"]
        if len(boxes) == 0:
            continue
        # normalised input u -> output v = (u - c) * z + 0.5, then mirrored if flipped
        bx = boxes.clone()
        bx[:, [0, 2]] = (bx[:, [0, 2]] - cx[k]) * zx[k] + 0.5
        bx[:, [1, 3]] = (bx[:, [1, 3]] - cy[k]) * zy[k] + 0.5
        if flip[k]:
            bx[:, [0, 2]] = 1 - bx[:, [2, 0]]
        cl = bx.clamp(0, 1)
        area = (cl[:, 2] - cl[:, 0]) * (cl[:, 3] - cl[:, 1])
        full = (bx[:, 2] - bx[:, 0]) * (bx[:, 3] - bx[:, 1])
        keep = (area > 0.4 * full) & ((cl[:, 2] - cl[:, 0]) * w >= 2) & \
               ((cl[:, 3] - cl[:, 1]) * h >= 2)
        nt = {key: v[keep] for key, v in t.items()}
        nt["boxes"] = cl[keep]
        targets[i] = nt
    return x01, targets
