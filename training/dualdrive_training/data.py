"""Reading a dualdrive dataset (docs/interfaces.md) into RAM, splitting it by drive, augmenting.

The whole dataset is decoded once into a uint8 tensor [N, 1, H, W] and cached as .npy next to the
run (datasets here are small: 80,000 frames of 160x120 are 1.5 GB).
"""
from __future__ import annotations

import csv
import hashlib
import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .errors import DatasetError

log = logging.getLogger(__name__)

LABEL_COLUMNS = [
    "frame", "drive", "tick", "time_s", "steering", "expert_steering", "speed_mps",
    "lateral_offset_m", "heading_error_rad", "curvature_1pm", "road", "time_of_day", "weather",
    "seed",
]
#: Columns the training code actually needs; the others may be absent.
REQUIRED_COLUMNS = ["frame", "drive", "steering", "road", "time_of_day", "weather"]
ROADS = ("highway", "city")
TIMES = ("day", "night")
WEATHERS = ("sunny", "rain", "clear")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def frames_sha256(root: Path, frames: list[str]) -> str:
    """sha256 over every frame's name and bytes, in order (a few seconds for 40,000 PNGs).

    labels.csv alone does not identify a dataset: re-rendering the same drives with a changed
    renderer gives identical labels and different pixels."""
    h = hashlib.sha256()
    for name in frames:
        h.update(name.encode() + b"\n")
        with open(root / name, "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def combine_sha256(*parts: str) -> str:
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


@dataclass
class SteeringDataset:
    """A dataset held in RAM. ``images`` is uint8 [N, 1, H, W]; ``steering`` float32 [N]."""

    root: Path
    frames: list[str]
    drives: np.ndarray          # [N] str
    conditions: np.ndarray      # [N] str, "road/time_of_day/weather"
    steering: torch.Tensor      # [N] float32, the training target (see load_dataset's target)
    images: torch.Tensor        # [N, 1, H, W] uint8
    ticks: np.ndarray           # [N] float, frame order within a drive
    labels_sha256: str
    #: sha256 over labels.csv and every frame's bytes: what identifies the data (and the cache).
    content_sha256: str = ""
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def height(self) -> int:
        return int(self.images.shape[2])

    @property
    def width(self) -> int:
        return int(self.images.shape[3])


def _read_png_gray(path: Path, width: int, height: int) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as im:
            if im.size != (width, height):
                raise DatasetError(path, "wrong image size", field="width x height",
                                   expected=f"{width}x{height}", found=f"{im.size[0]}x{im.size[1]}")
            if im.mode == "L":
                arr = np.asarray(im, dtype=np.uint8)
            elif im.mode in ("RGB", "RGBA"):
                # PIL's L conversion is ITU-R 601-2: 0.299 R + 0.587 G + 0.114 B (the contract).
                arr = np.asarray(im.convert("RGB").convert("L"), dtype=np.uint8)
            else:
                raise DatasetError(path, "unsupported PNG pixel mode", field="mode",
                                   expected="L (gray8) or RGB (rgb8)", found=im.mode)
    except DatasetError:
        raise
    except (OSError, ValueError) as e:
        raise DatasetError(path, f"cannot decode PNG ({e})") from e
    return arr


def read_labels(root: Path, target: str = "steering") -> tuple[list[dict], str]:
    """Read labels.csv, check its header, and keep the rows whose PNG exists.

    ``target`` is the label column (``steering``, or ``expert_steering``: the clean expert's
    command, the better target when the data was collected with noise injection)."""
    labels = root / "labels.csv"
    if not root.is_dir():
        raise DatasetError(root, "dataset directory does not exist")
    if not labels.is_file():
        raise DatasetError(labels, "labels.csv is missing (is this a dualdrive dataset directory?)")
    with open(labels, newline="") as f:
        reader = csv.DictReader(f)
        header = reader.fieldnames or []
        required = REQUIRED_COLUMNS + ([target] if target not in REQUIRED_COLUMNS else [])
        missing = [c for c in required if c not in header]
        if missing:
            raise DatasetError(labels, "header lacks required column(s)", field=",".join(missing),
                               expected=",".join(required), found=",".join(header))
        rows = []
        skipped = 0
        for lineno, row in enumerate(reader, start=2):
            if row.get("frame") in (None, ""):
                raise DatasetError(f"{labels}:{lineno}", "empty value", field="frame")
            try:
                s = float(row[target])
            except (TypeError, ValueError):
                raise DatasetError(f"{labels}:{lineno}", "not a number", field=target,
                                   expected="a float in [-1, 1]", found=repr(row[target])) from None
            if not math.isfinite(s) or abs(s) > 1.0 + 1e-6:
                raise DatasetError(f"{labels}:{lineno}", "out of range", field=target,
                                   expected="a float in [-1, 1]", found=s)
            for col, allowed in (("road", ROADS), ("time_of_day", TIMES), ("weather", WEATHERS)):
                if row[col] not in allowed:
                    raise DatasetError(f"{labels}:{lineno}", "unknown value", field=col,
                                       expected="|".join(allowed), found=repr(row[col]))
            if not (root / row["frame"]).is_file():
                skipped += 1  # contract: trust only rows whose PNG exists
                continue
            row["_target"] = s
            rows.append(row)
    if skipped:
        log.warning("%s: skipped %d row(s) whose PNG does not exist (yet)", labels, skipped)
    if not rows:
        raise DatasetError(labels, "no usable rows (no row whose PNG exists)")
    return rows, sha256_file(labels)


def read_dataset_json(root: Path) -> dict:
    meta_path = root / "dataset.json"
    if not meta_path.is_file():
        return {}
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(meta_path, f"invalid JSON ({e})") from e
    if meta.get("format") not in (None, "dualdrive-dataset"):
        raise DatasetError(meta_path, "not a dualdrive dataset", field="format",
                           expected="dualdrive-dataset", found=meta.get("format"))
    return meta


def load_dataset(root: str | os.PathLike, *, width: int = 160, height: int = 120,
                 cache_dir: str | os.PathLike | None = None, max_frames: int | None = None,
                 show_progress: bool = True, target: str = "steering") -> SteeringDataset:
    """Load labels and decode every PNG into RAM (uint8). Raises DatasetError on bad input.

    ``target``: the label column to train on (``steering`` or ``expert_steering``)."""
    root = Path(root)
    meta = read_dataset_json(root)
    for key, want in (("width", width), ("height", height)):
        if key in meta and int(meta[key]) != want:
            raise DatasetError(root / "dataset.json", "frame size differs from the model input",
                               field=key, expected=want, found=meta[key])
    rows, sha = read_labels(root, target)
    if max_frames is not None and len(rows) > max_frames:
        # Keep whole drives: take rows drive by drive in a fixed shuffled order.
        rows = _subsample_by_drive(rows, max_frames)
    frames = [r["frame"] for r in rows]
    # Keyed on the pixels too: a dataset re-rendered with identical labels must not reuse the
    # decoded frames of the old one.
    content = combine_sha256(sha, frames_sha256(root, frames))
    key = content[:16]
    cache = Path(cache_dir) / f"frames-{key}-{width}x{height}.npy" if cache_dir else None
    if cache is not None and cache.is_file():
        # Copy-on-write map: the frames stay in the page cache, which parallel runs on the same
        # data share, instead of a private copy per process (two runs used to need 2 x 10 GB).
        arr = np.load(cache, mmap_mode="c")
        log.info("mapped %d frames from cache %s", len(arr), cache)
    else:
        arr = np.empty((len(rows), 1, height, width), dtype=np.uint8)
        it = range(len(rows))
        if show_progress:
            from tqdm import tqdm
            it = tqdm(it, desc=f"decoding {root.name}", unit="png", mininterval=2.0)
        for i in it:
            arr[i, 0] = _read_png_gray(root / frames[i], width, height)
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            # A name of our own: parallel runs (train_all.sh) may build the same cache at once.
            tmp = cache.with_suffix(f".{os.getpid()}.tmp.npy")
            np.save(tmp, arr)
            os.replace(tmp, cache)
    return SteeringDataset(
        root=root,
        frames=frames,
        drives=np.array([r["drive"] for r in rows]),
        conditions=np.array([f'{r["road"]}/{r["time_of_day"]}/{r["weather"]}' for r in rows]),
        steering=torch.tensor([r["_target"] for r in rows], dtype=torch.float32),
        images=torch.from_numpy(arr),
        ticks=np.array([_num(r.get("tick"), i) for i, r in enumerate(rows)], dtype=np.float64),
        labels_sha256=sha,
        content_sha256=content,
        extra={"dataset_json": meta, "target": target},
    )


def with_training_only(base: SteeringDataset, extras: list[SteeringDataset]
                       ) -> tuple[SteeringDataset, np.ndarray]:
    """``base`` followed by the frames of ``extras``, and the indices of those extra frames.

    The extra frames are meant for the training set only (on-policy / DAgger recordings): the
    test and validation splits stay ``base``'s, so test numbers stay comparable between runs
    with and without them. Drive ids get the extra dataset's position as a prefix (``x1:7``)
    so they never merge with ``base``'s drives. ``labels_sha256`` becomes the sha256 of all the
    datasets' label hashes in order (``base``'s alone when there are no extras), and
    ``content_sha256`` likewise."""
    if not extras:
        return base, np.zeros(0, dtype=np.int64)
    for e in extras:
        if e.images.shape[1:] != base.images.shape[1:]:
            raise DatasetError(e.root, "frame size differs from the main dataset",
                               field="frames", expected=tuple(base.images.shape[1:]),
                               found=tuple(e.images.shape[1:]))
    drives = [base.drives.astype(str)] + [
        np.array([f"x{i + 1}:{d}" for d in e.drives]) for i, e in enumerate(extras)]
    sha = hashlib.sha256("\n".join([base.labels_sha256] + [e.labels_sha256 for e in extras])
                         .encode()).hexdigest()
    combined = SteeringDataset(
        root=base.root,
        frames=base.frames + [f for e in extras for f in e.frames],
        drives=np.concatenate(drives),
        conditions=np.concatenate([base.conditions] + [e.conditions for e in extras]),
        steering=torch.cat([base.steering] + [e.steering for e in extras]),
        images=torch.cat([base.images] + [e.images for e in extras]),
        ticks=np.concatenate([base.ticks] + [e.ticks for e in extras]),
        labels_sha256=sha,
        content_sha256=combine_sha256(base.content_sha256, *[e.content_sha256 for e in extras]),
        extra={**base.extra, "training_only": [str(e.root) for e in extras]},
    )
    return combined, np.arange(len(base), len(combined), dtype=np.int64)


def _num(v, default: float) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float(default)


def _subsample_by_drive(rows: list[dict], max_frames: int) -> list[dict]:
    by_drive: dict[str, list[dict]] = {}
    for r in rows:
        by_drive.setdefault(r["drive"], []).append(r)
    drives = sorted(by_drive)
    rng = np.random.default_rng(1234)
    rng.shuffle(drives)
    # Round-robin over conditions so every condition keeps some drives.
    by_cond: dict[str, list[str]] = {}
    for d in drives:
        r0 = by_drive[d][0]
        by_cond.setdefault(f'{r0["road"]}/{r0["time_of_day"]}/{r0["weather"]}', []).append(d)
    keep: list[str] = []
    total = 0
    queues = [list(v) for _, v in sorted(by_cond.items())]
    while total < max_frames and any(queues):
        for q in queues:
            if q and total < max_frames:
                d = q.pop(0)
                keep.append(d)
                total += len(by_drive[d])
    keep_set = set(keep)
    out = [r for r in rows if r["drive"] in keep_set]
    # Trim the last drives' tails if needed (a prefix of a drive is still one drive).
    return out[:max_frames] if len(out) > max_frames else out


def split_by_drive(drives: np.ndarray, conditions: np.ndarray, *, test_fraction: float = 15 / 80,
                   val_fraction: float = 0.1, seed: int = 0, ticks: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split frame indices into train / val / test; test by whole drives, stratified by condition.

    Test: per condition, the set of whole drives whose frame count is closest to
    ``test_fraction`` of that condition's frames (at least one drive when there are two or more;
    15,000 : 65,000 in the paper -> 15/80). A drive is never split between train and test.
    Mirrored copies keep their drive id (``sim mirror``); ids ``<drive>-m`` / ``<drive>_mirror``
    are grouped with their source too.
    Validation (early stopping, picking best.pt): the last ``val_fraction`` of every training
    drive by ``ticks`` (frame order when None) - datasets here have few drives per condition,
    so holding out whole drives for validation would starve the training set.
    """
    if len(drives) != len(conditions):
        raise ValueError("drives and conditions must have the same length")
    n = len(drives)
    groups = np.array([_drive_group(d) for d in drives])
    uniq, inverse, counts = np.unique(groups, return_inverse=True, return_counts=True)
    group_cond: dict[int, str] = {}
    for i, g in enumerate(inverse):
        group_cond.setdefault(int(g), str(conditions[i]))
    rng = np.random.default_rng(seed)
    is_test = np.zeros(len(uniq), dtype=bool)
    by_cond: dict[str, list[int]] = {}
    for g, c in group_cond.items():
        by_cond.setdefault(c, []).append(g)
    for c, gs in sorted(by_cond.items()):
        gs = list(gs)
        rng.shuffle(gs)
        if len(gs) < 2 or test_fraction <= 0:
            continue
        sizes = [int(counts[g]) for g in gs]
        target = test_fraction * sum(sizes)
        best: tuple[float, list[int]] | None = None
        if len(gs) <= 14:
            for mask in range(1, (1 << len(gs)) - 1):  # non-empty, not all
                pick = [i for i in range(len(gs)) if mask >> i & 1]
                err = abs(sum(sizes[i] for i in pick) - target)
                if best is None or err < best[0]:
                    best = (err, pick)
        else:
            pick, tot = [], 0
            for i in range(len(gs) - 1):
                if not pick or tot + sizes[i] / 2 <= target:
                    pick.append(i)
                    tot += sizes[i]
            best = (0.0, pick)
        for i in best[1]:
            is_test[gs[i]] = True
    test_mask = is_test[inverse]
    val_mask = np.zeros(n, dtype=bool)
    if val_fraction > 0:
        order_key = np.arange(n, dtype=np.float64) if ticks is None else ticks.astype(np.float64)
        for g in np.unique(inverse[~test_mask]):
            rows = np.nonzero((inverse == g) & ~test_mask)[0]
            cut = np.quantile(order_key[rows], 1 - val_fraction)
            val_mask[rows[order_key[rows] > cut]] = True
    train_mask = ~test_mask & ~val_mask
    return (np.nonzero(train_mask)[0], np.nonzero(val_mask)[0], np.nonzero(test_mask)[0])


def _drive_group(drive: str) -> str:
    d = str(drive)
    for suffix in ("-mirror", "_mirror", "-mirrored", "_mirrored", "-m", "_m"):
        if d.endswith(suffix):
            return d[: -len(suffix)]
    return d


# ----------------------------------------------------------------------------------- normalising
STEERING_MEAN = 0.5
STEERING_STD = 0.5


def to_input(images_u8: torch.Tensor, mean: float = STEERING_MEAN, std: float = STEERING_STD
             ) -> torch.Tensor:
    """uint8 [N,1,H,W] -> float model input, (pixel / 255 - mean) / std (the ONNX contract)."""
    return (images_u8.float() / 255.0 - mean) / std


def augment_steering(x01: torch.Tensor, y: torch.Tensor, *, p: float = 0.5,
                     generator: torch.Generator | None = None,
                     zoom: tuple[float, float] = (1.0, 1.2),
                     brightness: tuple[float, float] = (0.5, 1.5),
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Augment each sample with probability ``p`` (the paper's batch generator).

    An augmented sample gets a random zoom (centre crop scaled back up), a horizontal flip with
    probability 0.5 (the angle negated) and a random brightness factor. ``x01`` is float in [0, 1].
    """
    b = x01.shape[0]
    g = generator
    aug = torch.rand(b, generator=g) < p
    idx = torch.nonzero(aug).flatten()
    if len(idx) == 0:
        return x01, y
    x01 = x01.clone()
    y = y.clone()
    n = len(idx)
    z = torch.empty(n).uniform_(*zoom, generator=g)
    flip = torch.rand(n, generator=g) < 0.5
    br = torch.empty(n).uniform_(*brightness, generator=g)
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0] = torch.where(flip, -1.0, 1.0) / z
    theta[:, 1, 1] = 1.0 / z
    xs = x01[idx]
    grid = F.affine_grid(theta, list(xs.shape), align_corners=False)
    xs = F.grid_sample(xs.contiguous(), grid, mode="bilinear", padding_mode="border",
                       align_corners=False)
    xs = (xs * br.view(n, 1, 1, 1)).clamp_(0.0, 1.0)
    x01[idx] = xs
    y[idx] = torch.where(flip, -y[idx], y[idx])
    return x01, y
