"""Linear over-parameterisation while training, collapsed for export (ExpandNets, Guo et al. 2020).

Why: sessions 14-24 read the modified PilotNet's gap to PilotNet as a fitting limit (on its own
training drives its MSE is 44% above PilotNet's), and session 24's dead-unit revival - an
optimisation fix, not a capacity one - was the first lever in three sessions to move it. A
product of two linear maps computes nothing a single one cannot, but gradient descent on the
factors follows a different, preconditioned path (Arora, Cohen & Hazan 2018: depth acts as an
adaptive, momentum-like step on the product), which ExpandNets showed trains compact networks to
lower error than training the compact layers directly.

Each selected layer ``y = W x + b`` becomes ``y = B (A x) + b`` with no nonlinearity between:
``A`` is E x in, ``B`` is out x E, E = rate x out. :meth:`LinearExpansion.fold` multiplies the
factors back, so validation, best.pt and the ONNX export are the paper's 303,180-parameter
network (the same class and state_dict keys), and nothing changes at run time.

The factors start as the same function (a balanced SVD split: ``W = U S V^T``, ``A = sqrt(S) V^T``
stacked on small random rows, ``B = U sqrt(S)`` next to zero columns): the zero columns of ``B``
see the random rows' outputs, so they get a gradient at once and the extra width takes part.

Layers: every ``nn.Linear`` (the dense head: 2880 -> 100 is 95% of the parameters and cheap per
frame) and, with a pointwise rate, every 1x1 convolution (groups 1) whose output map has at most
``max_pointwise_positions`` positions: an expanded 1x1 convolution costs E x (in + out)
multiply-adds per position, which on the 60 x 80 and 30 x 40 maps would multiply the network's
training cost several times over, and on the 15 x 20 and 8 x 10 maps adds about one network's
worth.
"""
from __future__ import annotations

import copy

import torch
from torch import nn

#: 1x1 convolutions on maps larger than this (positions) are not expanded (see the module doc).
MAX_POINTWISE_POSITIONS = 300


class ExpansionError(ValueError):
    """A rate or a network the expansion cannot work with."""


class ExpandedLinear(nn.Module):
    """``B (A x) + b`` for a ``nn.Linear(in, out)``; the layer it stands for has weight ``B A``."""

    def __init__(self, layer: nn.Linear, width: int, generator: torch.Generator) -> None:
        super().__init__()
        a, b = _balanced_factors(layer.weight.detach().double(), width, generator)
        self.a = nn.Parameter(a.float())
        self.b = nn.Parameter(b.float())
        self.bias = nn.Parameter(layer.bias.detach().clone()) if layer.bias is not None else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = nn.functional.linear(x, self.a)
        return nn.functional.linear(h, self.b, self.bias)


class ExpandedPointwise(nn.Module):
    """Two 1x1 convolutions (in -> E -> out, no nonlinearity) for a 1x1 ``nn.Conv2d``."""

    def __init__(self, layer: nn.Conv2d, width: int, generator: torch.Generator) -> None:
        super().__init__()
        out_ch, in_ch = layer.weight.shape[:2]
        a, b = _balanced_factors(layer.weight.detach().double().view(out_ch, in_ch), width,
                                 generator)
        self.a = nn.Parameter(a.float().view(width, in_ch, 1, 1))
        self.b = nn.Parameter(b.float().view(out_ch, width, 1, 1))
        self.bias = nn.Parameter(layer.bias.detach().clone()) if layer.bias is not None else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = nn.functional.conv2d(x, self.a)
        return nn.functional.conv2d(h, self.b, self.bias)


def _balanced_factors(w: torch.Tensor, width: int,
                      generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(A, B) with B @ A == w (out x in), A width x in, B out x width, balanced singular values."""
    out_f, in_f = w.shape
    rank = min(out_f, in_f)
    if width < rank:
        raise ExpansionError(f"expanded width {width} is below the layer's rank bound {rank}")
    u, s, vh = torch.linalg.svd(w, full_matrices=False)
    root = s.clamp_min(0.0).sqrt()
    a = torch.zeros(width, in_f, dtype=torch.float64)
    b = torch.zeros(out_f, width, dtype=torch.float64)
    a[:rank] = root[:, None] * vh
    b[:, :rank] = u * root[None, :]
    # the extra rows: random, with the typical norm of the real ones (their B columns are zero)
    scale = float(root.median()) if rank else 1.0
    extra = width - rank
    if extra:
        a[rank:] = torch.randn(extra, in_f, generator=generator, dtype=torch.float64) * (
            (scale if scale > 0 else 1.0) / in_f ** 0.5)
    return a, b


def _pointwise_positions(net: nn.Module, input_shape: tuple[int, ...]) -> dict[str, int]:
    """Output positions (H x W) of every 1x1 convolution (groups 1), by module name."""
    sizes: dict[str, int] = {}
    hooks = []
    for name, m in net.named_modules():
        if isinstance(m, nn.Conv2d) and m.kernel_size == (1, 1) and m.groups == 1:
            hooks.append(m.register_forward_hook(
                lambda mod, inp, out, name=name: sizes.__setitem__(name, out.shape[2] * out.shape[3])))
    was_training = net.training
    try:
        with torch.no_grad():
            net.eval()(torch.zeros(1, *input_shape))
    finally:
        for h in hooks:
            h.remove()
        net.train(was_training)
    return sizes


def _set_module(root: nn.Module, name: str, new: nn.Module) -> None:
    parent_name, _, child = name.rpartition(".")
    parent = root.get_submodule(parent_name) if parent_name else root
    setattr(parent, child, new)


class LinearExpansion(nn.Module):
    """A steering network with its dense layers (and, optionally, its small 1x1 convolutions)
    trained as products of two factors; ``fold()`` gives the plain network back."""

    def __init__(self, plain: nn.Module, dense_rate: int, pointwise_rate: int = 0,
                 input_shape: tuple[int, ...] = (1, 120, 160),
                 max_pointwise_positions: int = MAX_POINTWISE_POSITIONS, seed: int = 0) -> None:
        super().__init__()
        if dense_rate < 1:
            raise ExpansionError(f"dense expansion rate: expected an integer >= 1, found "
                                 f"{dense_rate}")
        if pointwise_rate < 0:
            raise ExpansionError(f"pointwise expansion rate: expected an integer >= 0 (0: off), "
                                 f"found {pointwise_rate}")
        gen = torch.Generator().manual_seed(seed)
        # the plain layout, outside the module tree (its parameters are not trained)
        self._template = [copy.deepcopy(plain).float()]
        self.net = copy.deepcopy(plain).float()
        positions = _pointwise_positions(self.net, input_shape) if pointwise_rate else {}
        self.expanded: list[str] = []
        for name, m in list(self.net.named_modules()):
            if isinstance(m, nn.Linear):
                _set_module(self.net, name, ExpandedLinear(m, dense_rate * m.out_features, gen))
                self.expanded.append(name)
            elif (name in positions and positions[name] <= max_pointwise_positions):
                _set_module(self.net, name,
                            ExpandedPointwise(m, pointwise_rate * m.out_channels, gen))
                self.expanded.append(name)
        if not self.expanded:
            raise ExpansionError(f"{type(plain).__name__}: no dense layer or small 1x1 "
                                 "convolution to expand")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)

    @torch.no_grad()
    def fold(self) -> nn.Module:
        """The plain network whose output equals this one's (the factors multiplied back)."""
        plain = copy.deepcopy(self._template[0])
        for name in self.expanded:
            src = self.net.get_submodule(name)
            dst = plain.get_submodule(name)
            dst.weight.copy_(_product(src).to(dst.weight.dtype))
            if dst.bias is not None:
                dst.bias.copy_(src.bias)
        plain_params = dict(plain.named_parameters())
        for name, q in self.net.named_parameters():
            if not any(name == f"{e}.{leaf}" for e in self.expanded for leaf in ("a", "b", "bias")):
                plain_params[name].copy_(q)
        for name, buf in self.net.named_buffers():
            plain.get_buffer(name).copy_(buf)
        for q in plain.parameters():
            q.requires_grad_(False)
        return plain.eval()


def _product(layer: ExpandedLinear | ExpandedPointwise) -> torch.Tensor:
    """The collapsed weight, multiplied in float64 so the fold adds no rounding of its own."""
    if isinstance(layer, ExpandedLinear):
        return layer.b.double() @ layer.a.double()
    out_ch, width = layer.b.shape[:2]
    return (layer.b.double().view(out_ch, width) @ layer.a.double().view(width, -1)).view(
        out_ch, -1, 1, 1)
