"""Load a shipped ONNX model's weights back into its PyTorch module.

Why: checkpoints (``best.pt``) live in run directories that are not shipped; the ONNX files in
``models/`` are. Fine-tuning a shipped model (``--init models/pilotnet_modified.onnx``) or using
it as a distillation teacher needs its weights in PyTorch.

How: the exporter writes one ONNX ``Conv`` per ``nn.Conv2d`` and one ``Gemm`` (or ``MatMul`` +
``Add``) per ``nn.Linear``, in the order the forward pass runs them. We record that order with
forward hooks on a dummy input and pair the modules with the graph's nodes one to one. A
``BatchNorm2d`` after a convolution was folded into it at export; it is set to the identity
(mean 0, variance 1 - eps, scale 1, shift = the folded bias), so the module computes exactly
the exported function in eval mode. The result is checked against onnxruntime when it is
installed.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .errors import CheckpointError

log = logging.getLogger(__name__)


def _execution_order(model: nn.Module, input_shape: tuple[int, ...]) -> list[nn.Module]:
    order: list[nn.Module] = []
    hooks = [m.register_forward_hook(lambda mod, _i, _o: order.append(mod))
             for m in model.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    was = model.training
    try:
        model.eval()
        with torch.no_grad():
            model(torch.zeros(*input_shape))
    finally:
        for h in hooks:
            h.remove()
        model.train(was)
    return order


def _following_batchnorm(model: nn.Module) -> dict[int, nn.BatchNorm2d]:
    """conv module id -> the BatchNorm2d registered right after it in the same Sequential."""
    out: dict[int, nn.BatchNorm2d] = {}
    for m in model.modules():
        if isinstance(m, nn.Sequential):
            kids = list(m.children())
            for a, b in zip(kids, kids[1:]):
                if isinstance(a, nn.Conv2d) and isinstance(b, nn.BatchNorm2d):
                    out[id(a)] = b
    return out


def _weighted_nodes(path: Path, graph) -> list[tuple[str, np.ndarray, np.ndarray | None]]:
    """(op, weight as PyTorch lays it out, bias or None) for every Conv / Gemm / MatMul node."""
    from onnx import numpy_helper

    inits = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    consumers: dict[str, list] = {}
    for n in graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    nodes = []
    for n in graph.node:
        if n.op_type == "Conv":
            w = inits.get(n.input[1])
            if w is None:
                raise CheckpointError(f"{path}: Conv node {n.name!r} has no constant weight")
            b = inits.get(n.input[2]) if len(n.input) > 2 else None
            nodes.append(("Conv", w, b))
        elif n.op_type == "Gemm":
            attrs = {a.name: a for a in n.attribute}
            w = inits.get(n.input[1])
            if w is None:
                raise CheckpointError(f"{path}: Gemm node {n.name!r} has no constant weight")
            trans_b = attrs["transB"].i if "transB" in attrs else 0
            b = inits.get(n.input[2]) if len(n.input) > 2 else None
            nodes.append(("Gemm", w if trans_b else w.T, b))
        elif n.op_type == "MatMul" and n.input[1] in inits:
            w = inits[n.input[1]].T
            b = None
            for c in consumers.get(n.output[0], []):
                if c.op_type == "Add":
                    other = [i for i in c.input if i != n.output[0]]
                    if other and other[0] in inits:
                        b = inits[other[0]]
            nodes.append(("MatMul", w, b))
    return nodes


def load_onnx_weights(model: nn.Module, path: str | Path,
                      input_shape: tuple[int, ...] = (1, 1, 120, 160)) -> nn.Module:
    """Copy the weights of the ONNX file at ``path`` into ``model`` (same architecture).

    Raises ``CheckpointError`` naming the file and the first layer that does not fit.
    """
    path = Path(path)
    try:
        import onnx
    except ImportError as e:  # pragma: no cover - onnx is a dependency of the package
        raise CheckpointError(f"{path}: reading ONNX weights needs the onnx package") from e
    if not path.is_file():
        raise CheckpointError(f"{path}: ONNX file does not exist")
    try:
        proto = onnx.load(str(path))
    except Exception as e:  # noqa: BLE001 - onnx raises many types
        raise CheckpointError(f"{path}: cannot read ONNX model ({e})") from e
    nodes = _weighted_nodes(path, proto.graph)
    # The file's own (static) input shape: a detector fine-tuned at another --input-scale is
    # loaded from a file exported at the old size, and the check below must feed the file that.
    input_shape = _static_input_shape(proto.graph) or tuple(input_shape)
    modules = _execution_order(model, input_shape)
    if len(nodes) != len(modules):
        raise CheckpointError(f"{path}: {len(nodes)} Conv/Gemm/MatMul layers in the file, the "
                              f"model has {len(modules)} Conv2d/Linear layers (another "
                              "architecture?)")
    bns = _following_batchnorm(model)
    with torch.no_grad():
        for k, ((op, w, b), m) in enumerate(zip(nodes, modules)):
            if tuple(w.shape) != tuple(m.weight.shape):
                raise CheckpointError(f"{path}: layer {k} ({op}): weight shape expected "
                                      f"{tuple(m.weight.shape)}, found {tuple(w.shape)}")
            m.weight.copy_(torch.from_numpy(np.array(w, dtype=np.float32)))
            bn = bns.get(id(m))
            if bn is not None:
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0 - bn.eps)
                bn.weight.fill_(1.0)
                bn.bias.copy_(torch.from_numpy(np.array(b, dtype=np.float32)) if b is not None else torch.zeros_like(bn.bias))
            elif m.bias is not None:
                if b is None:
                    raise CheckpointError(f"{path}: layer {k} ({op}) has no bias in the file")
                m.bias.copy_(torch.from_numpy(np.array(b, dtype=np.float32)))
            elif b is not None and np.any(b != 0):
                raise CheckpointError(f"{path}: layer {k} ({op}) has a bias in the file, the "
                                      "model's layer has none")
    _check_against_onnxruntime(model, path, input_shape)
    log.info("weights of %d layers loaded from %s", len(modules), path)
    return model


def _static_input_shape(graph) -> tuple[int, ...] | None:
    """The first graph input's shape when every dimension is a fixed number, else None."""
    if not graph.input:
        return None
    dims = graph.input[0].type.tensor_type.shape.dim
    shape = tuple(int(d.dim_value) for d in dims)
    if not shape or any(d <= 0 or dd.dim_param for d, dd in zip(shape, dims)):
        return None
    return shape


def onnx_input_hw(path: str | Path) -> tuple[int, int]:
    """Height and width of an ONNX image model's (static) input, e.g. a detector exported with
    ``--input-scale``; (120, 160) when the file does not fix them."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: ONNX file does not exist")
    try:
        import onnx

        graph = onnx.load(str(path), load_external_data=False).graph
    except Exception as e:  # noqa: BLE001 - onnx raises many types
        raise CheckpointError(f"{path}: cannot read ONNX model ({e})") from e
    shape = _static_input_shape(graph)
    if shape is None or len(shape) != 4:
        return 120, 160
    return shape[2], shape[3]


def _check_against_onnxruntime(model: nn.Module, path: Path, input_shape: tuple[int, ...]) -> None:
    try:
        import onnxruntime as ort
    except ImportError:
        log.warning("onnxruntime not installed: %s loaded without an output check", path)
        return
    x = torch.linspace(-1.0, 1.0, int(np.prod(input_shape))).reshape(input_shape)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    expected = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})
    was = model.training
    model.eval()
    with torch.no_grad():
        got = model(x)
    model.train(was)
    got = got if isinstance(got, (tuple, list)) else (got,)
    for e, g in zip(expected, got):
        g = g.detach().numpy().reshape(e.shape)
        err = float(np.abs(e - g).max())
        scale = max(1.0, float(np.abs(e).max()))
        if err > 1e-4 * scale:
            raise CheckpointError(f"{path}: the loaded PyTorch model differs from the ONNX "
                                  f"file's output by {err:.3g} (expected <= {1e-4 * scale:.3g})")
