"""Putting a model into models/: ONNX with metadata + golden fixtures + parity check."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import torch
from torch import nn

from . import export as ex
from .data import STEERING_MEAN, STEERING_STD
from .detector import BOX_CODER_WEIGHTS, CLASSES, MobileNetSSD

log = logging.getLogger(__name__)

DETECTOR_MEAN = 0.5
DETECTOR_STD = 0.5


def synthetic_frame(h: int = 120, w: int = 160, seed: int = 0) -> np.ndarray:
    """A deterministic road-like uint8 gray frame [h, w] (sky, road trapezoid, lane marks, noise)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.where(yy < h * 0.45, 170 + 40 * (yy / h), 60 + 30 * (yy / h))
    horizon = h * 0.45
    t = np.clip((yy - horizon) / (h - horizon), 0, 1)
    for lane_x in (0.5,):
        centre = w * lane_x + (t ** 2) * 10
        half = 2 + 20 * t
        for off in (-1, 1):
            mark = np.abs(xx - (centre + off * (8 + 55 * t))) < (0.5 + 1.5 * t)
            img = np.where(mark & (yy > horizon), 230, img)
        del half
    img += rng.normal(0, 6, size=img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def frame_to_input(frame_u8: np.ndarray, mean: float, std: float) -> torch.Tensor:
    x = torch.from_numpy(np.ascontiguousarray(frame_u8)).float().div(255.0)
    return ((x - mean) / std).view(1, 1, *frame_u8.shape)


def content_metadata(dataset_content_sha256: str | None) -> dict[str, str]:
    return ({"dualdrive.dataset_content_sha256": dataset_content_sha256}
            if dataset_content_sha256 else {})


def ship_steering(model: nn.Module, name: str, models_dir: str | Path, *, dataset_sha256: str,
                  test_metrics: dict, fixture_frame: np.ndarray | None = None,
                  dataset_content_sha256: str | None = None) -> dict:
    models_dir = Path(models_dir)
    path = models_dir / f"{name}.onnx"
    ex.export_model(model, path, task="steering", model_name=name, input_shape=(1, 1, 120, 160),
                    mean=[STEERING_MEAN], std=[STEERING_STD], dataset_sha256=dataset_sha256,
                    test_metrics=ex.clean_metrics(test_metrics),
                    extra_metadata=content_metadata(dataset_content_sha256))
    frame = synthetic_frame() if fixture_frame is None else fixture_frame
    x = frame_to_input(frame, STEERING_MEAN, STEERING_STD)
    shapes = ex.write_fixtures(model, name, x, models_dir / "fixtures", ex.STEERING_OUTPUTS)
    diff = ex.check_parity(model, path, x)
    _update_manifest(models_dir, name, shapes, path, diff)
    return {"path": str(path), "shapes": shapes, "ort_max_abs_diff": diff}


def detector_metadata(model: MobileNetSSD) -> dict[str, str]:
    return {
        "dualdrive.classes": ",".join(CLASSES),
        "dualdrive.anchors": json.dumps(model.anchor_spec.to_json_dict()),
        "dualdrive.box_coder_weights": ",".join(f"{w:g}" for w in BOX_CODER_WEIGHTS),
        "dualdrive.score_activation": "softmax",
    }


def ship_detector(model: MobileNetSSD, models_dir: str | Path, *, dataset_sha256: str,
                  test_metrics: dict, fixture_frame: np.ndarray | None = None,
                  name: str = "detector", dataset_content_sha256: str | None = None) -> dict:
    models_dir = Path(models_dir)
    path = models_dir / f"{name}.onnx"
    h, w = model.cfg.input_hw
    ex.export_model(model, path, task="detection", model_name=name,
                    input_shape=(1, model.cfg.in_channels, h, w), mean=[DETECTOR_MEAN],
                    std=[DETECTOR_STD], dataset_sha256=dataset_sha256,
                    test_metrics=ex.clean_metrics(test_metrics),
                    extra_metadata=detector_metadata(model)
                    | content_metadata(dataset_content_sha256))
    frame = synthetic_frame(h, w) if fixture_frame is None else fixture_frame
    x = frame_to_input(frame, DETECTOR_MEAN, DETECTOR_STD)
    if tuple(x.shape[-2:]) != (h, w):
        # a detector with --input-scale: the fixture is the frame resized as brake-proc does
        x = torch.nn.functional.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)
    shapes = ex.write_fixtures(model, name, x, models_dir / "fixtures", ex.DETECTOR_OUTPUTS)
    ex.write_f32(models_dir / "fixtures" / f"{name}.anchors.f32", model.anchors)
    shapes["anchors"] = list(model.anchors.shape)
    diff = ex.check_parity(model, path, x)
    _update_manifest(models_dir, name, shapes, path, diff)
    return {"path": str(path), "shapes": shapes, "ort_max_abs_diff": diff}


def _update_manifest(models_dir: Path, name: str, shapes: dict, onnx_path: Path,
                     diff: float | None) -> None:
    import fcntl

    fixtures = models_dir / "fixtures"
    fixtures.mkdir(parents=True, exist_ok=True)
    man_path = fixtures / "manifest.json"
    import hashlib
    import tempfile

    key = hashlib.sha1(str(fixtures.resolve()).encode()).hexdigest()[:12]
    with open(Path(tempfile.gettempdir()) / f"dualdrive-manifest-{key}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # several training runs may export at once
        man = json.loads(man_path.read_text()) if man_path.is_file() else {}
        man[name] = {"onnx": onnx_path.name, "input": f"{name}.input.f32",
                     "outputs": {k: f"{name}.{k}.f32" for k in shapes if k not in ("input",)},
                     "shapes": shapes, "tolerance": 1e-4,
                     "onnxruntime_max_abs_diff": diff}
        tmp = man_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(man, indent=2, sort_keys=True) + "\n")
        tmp.replace(man_path)
    write_fixtures_readme(fixtures)


FIXTURES_README = """\
# Golden fixtures for the Rust golden test

Written by `dualdrive-make-test-models` / the training CLIs (package `training/`) every time a model
in `models/` is (re)exported, so they always match the `.onnx` files beside them.
All files are raw little-endian `f32`, row-major (C order), no header. `manifest.json` lists every
file and its shape; tolerance for tract vs PyTorch: 1e-4 (absolute).

| file | shape | what |
|---|---|---|
| `pilotnet.input.f32` | [1, 1, 120, 160] | model input, already normalised: (pixel / 255 - 0.5) / 0.5 |
| `pilotnet.steering.f32` | [1, 1] | PyTorch output `steering` |
| `pilotnet_modified.input.f32` | [1, 1, 120, 160] | as above |
| `pilotnet_modified.steering.f32` | [1, 1] | PyTorch output `steering` |
| `detector.input.f32` | [1, 1, 120, 160] | normalised gray frame, (pixel / 255 - 0.5) / 0.5 |
| `detector.cls_logits.f32` | [1, A, 3] | raw logits (softmax over the last axis; 0 = background) |
| `detector.bbox_regression.f32` | [1, A, 4] | dx, dy, dw, dh (box coder weights 10, 10, 5, 5) |
| `detector.anchors.f32` | [A, 4] | cx, cy, w, h normalised to the input, the order of the outputs |

A (number of anchors) is in `manifest.json` and follows from `dualdrive.anchors` in the ONNX
metadata (torchvision `DefaultBoxGenerator` semantics); the Rust side should rebuild the anchors
from the metadata and compare them with `detector.anchors.f32`.
The input tensor's name is `input` in every model.
"""


def write_fixtures_readme(fixtures: Path) -> None:
    fixtures.mkdir(parents=True, exist_ok=True)
    (fixtures / "README.md").write_text(FIXTURES_README)
