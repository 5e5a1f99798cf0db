"""ONNX export with the metadata contract of docs/interfaces.md, and golden fixtures for Rust."""
from __future__ import annotations

import copy
import inspect
import json
import logging
from pathlib import Path

import numpy as np
import torch
from torch import nn

log = logging.getLogger(__name__)

OPSET = 13
INPUT_NAME = "input"
STEERING_OUTPUTS = ("steering",)
DETECTOR_OUTPUTS = ("cls_logits", "bbox_regression")


def _export(model: nn.Module, x: torch.Tensor, path: Path, output_names: tuple[str, ...]) -> None:
    kwargs = dict(opset_version=OPSET, input_names=[INPUT_NAME], output_names=list(output_names),
                  do_constant_folding=True)
    if "dynamo" in inspect.signature(torch.onnx.export).parameters:
        kwargs["dynamo"] = False  # the legacy exporter: static shapes that tract accepts
    torch.onnx.export(model, (x,), str(path), **kwargs)


def export_model(model: nn.Module, path: str | Path, *, task: str, model_name: str,
                 input_shape: tuple[int, int, int, int], mean: list[float], std: list[float],
                 dataset_sha256: str, test_metrics: dict, color: str = "gray",
                 extra_metadata: dict[str, str] | None = None) -> Path:
    """Export ``model`` (batch 1, static shapes) to ``path`` and write ``metadata_props``."""
    import onnx

    if task not in ("steering", "detection"):
        raise ValueError(f"task must be 'steering' or 'detection', got {task!r}")
    if len(model_name.encode()) > 31:
        raise ValueError(f"model_name {model_name!r} is longer than 31 bytes")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    m = copy.deepcopy(model).to(memory_format=torch.contiguous_format).eval().cpu()
    x = torch.zeros(*input_shape)
    outputs = STEERING_OUTPUTS if task == "steering" else DETECTOR_OUTPUTS
    tmp = path.with_suffix(".tmp.onnx")
    with torch.no_grad():
        _export(m, x, tmp, outputs)
    proto = onnx.load(str(tmp))
    meta = {
        "dualdrive.task": task,
        "dualdrive.model_name": model_name,
        "dualdrive.input_layout": "NCHW",
        "dualdrive.input_shape": ",".join(str(int(d)) for d in input_shape),
        "dualdrive.input_color": color,
        "dualdrive.input_resize": "stretch",
        "dualdrive.input_mean": ",".join(repr(float(v)) for v in mean),
        "dualdrive.input_std": ",".join(repr(float(v)) for v in std),
        "dualdrive.dataset_sha256": dataset_sha256,
        "dualdrive.test_metrics": json.dumps(test_metrics, sort_keys=True, allow_nan=False,
                                             default=_json_default),
    }
    meta.update(extra_metadata or {})
    del proto.metadata_props[:]
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, str(v)
    proto.producer_name = "dualdrive_training"
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    tmp.unlink(missing_ok=True)
    log.info("wrote %s (%.1f kB)", path, path.stat().st_size / 1024)
    return path


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, torch.Tensor):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def clean_metrics(d):
    """Replace NaN/inf by None so metadata stays strict JSON."""
    if isinstance(d, dict):
        return {k: clean_metrics(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [clean_metrics(v) for v in d]
    if isinstance(d, float) and not np.isfinite(d):
        return None
    return d


def read_metadata(path: str | Path) -> dict[str, str]:
    import onnx

    proto = onnx.load(str(path))
    return {p.key: p.value for p in proto.metadata_props}


def write_f32(path: Path, t: torch.Tensor) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    t.detach().cpu().contiguous().numpy().astype("<f4").tofile(path)


def write_fixtures(model: nn.Module, model_name: str, x: torch.Tensor, fixtures_dir: str | Path,
                   output_names: tuple[str, ...]) -> dict[str, list[int]]:
    """Write ``<name>.input.f32`` and ``<name>.<output>.f32`` (PyTorch eval outputs)."""
    fixtures_dir = Path(fixtures_dir)
    m = copy.deepcopy(model).to(memory_format=torch.contiguous_format).eval().cpu()
    with torch.no_grad():
        out = m(x)
    outs = out if isinstance(out, tuple) else (out,)
    if len(outs) != len(output_names):
        raise ValueError(f"model returned {len(outs)} outputs, expected {output_names}")
    write_f32(fixtures_dir / f"{model_name}.input.f32", x)
    shapes = {"input": list(x.shape)}
    for name, o in zip(output_names, outs):
        write_f32(fixtures_dir / f"{model_name}.{name}.f32", o)
        shapes[name] = list(o.shape)
    return shapes


def onnxruntime_outputs(path: str | Path, x: torch.Tensor) -> list[np.ndarray] | None:
    """Run the ONNX file in onnxruntime if it is installed (None otherwise)."""
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(None, {INPUT_NAME: x.numpy().astype(np.float32)})


def check_parity(model: nn.Module, path: str | Path, x: torch.Tensor, atol: float = 1e-4
                 ) -> float | None:
    """Max |torch - onnxruntime| over all outputs; raises if above ``atol``. None without ORT."""
    ref = onnxruntime_outputs(path, x)
    if ref is None:
        log.warning("onnxruntime is not installed: parity torch vs ONNX not checked here "
                    "(the Rust golden test checks it with tract)")
        return None
    m = copy.deepcopy(model).to(memory_format=torch.contiguous_format).eval().cpu()
    with torch.no_grad():
        out = m(x)
    outs = out if isinstance(out, tuple) else (out,)
    diff = max(float(np.abs(o.numpy() - r).max()) for o, r in zip(outs, ref))
    if diff > atol:
        raise AssertionError(f"{path}: ONNX output differs from PyTorch by {diff:.3g} > {atol}")
    return diff
