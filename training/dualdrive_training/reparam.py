"""BatchNorm during training only, folded into the convolutions for export (re-parameterisation).

Why: the modified PilotNet (no BatchNorm in the paper's architecture) is optimisation-limited on
our data: its training loss equals its validation MSE. A BatchNorm2d after every convolution that
feeds a ReLU conditions the optimisation; in eval mode each one is an affine map per channel, so
it folds exactly into the preceding convolution:

    W' = W * gamma / sqrt(var + eps),   b' = (b - mean) * gamma / sqrt(var + eps) + beta

:meth:`BatchNormTrainer.fold` returns the plain network (the same class, state_dict keys and
parameter count as ``build_steering_model(name)``) computing the BN network's eval function, so
checkpoints (best.pt) and the ONNX export are the paper's architecture and nothing changes at
run time. For a SeparableConv2d (depthwise without bias, then pointwise with bias) the BN sits
after, and folds into, the pointwise convolution.

:meth:`BatchNormTrainer.calibrate` starts a BN network from trained plain weights (``--init``)
as the same function: each BN gets the statistics of its input over a few training batches as
running statistics and as its affine (gamma = sqrt(var + eps), beta = mean), so it is the
identity in eval mode and about the identity in train mode.
"""
from __future__ import annotations

import copy
from typing import Iterable

import torch
from torch import nn

from .models import SeparableConv2d


def _last_conv(layer: nn.Module) -> nn.Conv2d | None:
    """The convolution whose output a BN after ``layer`` normalises (None: not a conv layer)."""
    if isinstance(layer, SeparableConv2d):
        return layer[-1]
    if isinstance(layer, nn.Conv2d):
        return layer
    return None


class BatchNormTrainer(nn.Module):
    """A steering network (``features`` + ``head``) with a BatchNorm2d after each convolution
    layer of ``features`` that feeds a ReLU; ``fold()`` gives the plain network back."""

    def __init__(self, plain: nn.Module, eps: float = 1e-5, momentum: float = 0.1) -> None:
        super().__init__()
        self.net = copy.deepcopy(plain)
        self.bn = nn.ModuleDict()
        feats = list(self.net.features)
        for i, layer in enumerate(feats):
            conv = _last_conv(layer)
            if conv is None:
                continue
            if i + 1 >= len(feats) or not isinstance(feats[i + 1], nn.ReLU):
                raise ValueError(f"features[{i}] ({type(layer).__name__}) does not feed a ReLU")
            if conv.bias is None:
                raise ValueError(f"features[{i}]: the convolution a BN folds into needs a bias")
            self.bn[str(i)] = nn.BatchNorm2d(conv.out_channels, eps=eps, momentum=momentum)
        if not len(self.bn):
            raise ValueError(f"{type(plain).__name__}: no convolution to put a BatchNorm after")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.net.features):
            x = layer(x)
            bn = self.bn[str(i)] if str(i) in self.bn else None
            if bn is not None:
                x = bn(x)
        return self.net.head(x)

    @torch.no_grad()
    def fold(self) -> nn.Module:
        """The plain network (no BN) whose output equals this network's eval-mode output."""
        plain = copy.deepcopy(self.net).float()
        for key, bn in self.bn.items():
            conv = _last_conv(plain.features[int(key)])
            scale = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
            w = conv.weight.double() * scale.view(-1, 1, 1, 1)
            b = (conv.bias.double() - bn.running_mean.double()) * scale + bn.bias.double()
            conv.weight.copy_(w.to(conv.weight.dtype))
            conv.bias.copy_(b.to(conv.bias.dtype))
        for q in plain.parameters():
            q.requires_grad_(False)
        return plain.eval()

    @torch.no_grad()
    def calibrate(self, inputs: Iterable[torch.Tensor]) -> int:
        """Set every BN to the statistics of its input over ``inputs`` (batches of network
        inputs): running_mean = beta = mean, running_var = var, gamma = sqrt(var + eps). The
        network then computes the plain ``net``'s function in eval mode (exactly, up to
        rounding) and in train mode on batches like these (approximately). Returns the number
        of samples seen."""
        sums = {k: 0.0 for k in self.bn}
        sq = {k: 0.0 for k in self.bn}
        count = {k: 0 for k in self.bn}
        n = 0
        was_training = self.training
        self.net.eval()
        for x in inputs:
            h = x
            for i, layer in enumerate(self.net.features):
                h = layer(h)
                key = str(i)
                if key in self.bn:
                    hd = h.double()
                    sums[key] = sums[key] + hd.sum(dim=(0, 2, 3))
                    sq[key] = sq[key] + (hd * hd).sum(dim=(0, 2, 3))
                    count[key] += h.shape[0] * h.shape[2] * h.shape[3]
            n += x.shape[0]
        if n == 0:
            raise ValueError("calibrate: no input batches")
        for key, bn in self.bn.items():
            mean = sums[key] / count[key]
            var = (sq[key] / count[key] - mean * mean).clamp_min(0.0)
            bn.running_mean.copy_(mean.float())
            bn.running_var.copy_(var.float())
            bn.weight.copy_(torch.sqrt(var + bn.eps).float())
            bn.bias.copy_(mean.float())
            bn.num_batches_tracked.zero_()
        self.train(was_training)
        return n

    @torch.no_grad()
    def recompute_statistics(self, inputs: Iterable[torch.Tensor]) -> int:
        """Replace the BN running statistics by their exact average over ``inputs`` (train-mode
        batch statistics, as "precise BN"; the affine parameters stay). Used for a weight
        average, whose BN inputs differ from the live network's. Returns the samples seen."""
        saved = {k: bn.momentum for k, bn in self.bn.items()}
        was_training = self.training
        for bn in self.bn.values():
            bn.reset_running_stats()
            bn.momentum = None  # cumulative average over the batches
        self.train()
        n = 0
        try:
            for x in inputs:
                self(x)
                n += x.shape[0]
        finally:
            for k, bn in self.bn.items():
                bn.momentum = saved[k]
            self.train(was_training)
        return n
