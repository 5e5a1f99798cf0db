"""Revive dead ReLU units without changing what the network computes (ReDo, Sokar et al. 2023).

Why: session 24 counted the units of the shipped steering networks that never fire on 3,000
training frames: the modified PilotNet had 29 of its 100 first dense units dead (39 under 1%
active), 4 of the 10 last hidden units (7 under 1%) and 2 of the 12 channels of its first 1x1
bottleneck. A dead ReLU gets no gradient, so those weights - a third of the 288,100 in the big
dense layer - are lost to training for good, in a network whose gap to PilotNet sessions 14-23
read as a capacity limit.

A dead unit is given new incoming weights (He normal) and a bias that makes it fire on half of
the sample, and its outgoing weights are set to zero: the network's output on the sample is
exactly what it was (the unit still adds nothing; on other frames too wherever the unit was
silent, which is what calling it dead bets on), but the unit is alive again, and the gradient reaches its
outgoing weights from the first step on. The architecture and the parameter count do not change.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Iterable

import torch
from torch import nn

from .models import SeparableConv2d

log = logging.getLogger("dualdrive.revive")


class ReviveError(ValueError):
    """The network's layout is not one whose ReLU units this module knows how to revive."""


@dataclass
class ReluSite:
    """One ReLU with the layer that feeds it (``producer``) and the one that reads it (``consumer``)."""

    name: str
    producer: nn.Module            # nn.Linear or nn.Conv2d (groups 1) whose output rows are the units
    consumer: nn.Module | None     # nn.Linear, nn.Conv2d (groups 1) or SeparableConv2d; None: output
    flattened: bool = False        # a Flatten between the ReLU and a Linear consumer
    units: int = 0


@dataclass
class ReviveReport:
    """What :func:`revive_dead_units` found and did, per ReLU site."""

    sites: list[dict] = field(default_factory=list)
    #: parameters touched and the index (a tuple of slices / index tensors) of what changed
    touched: list[tuple[nn.Parameter, tuple]] = field(default_factory=list)

    @property
    def revived(self) -> int:
        return sum(s["revived"] for s in self.sites)

    def summary(self) -> str:
        return ", ".join(f"{s['site']} {s['revived']}/{s['units']}" for s in self.sites)


def _weighted(m: nn.Module) -> bool:
    return isinstance(m, (nn.Linear, nn.Conv2d, SeparableConv2d))


def relu_sites(model: nn.Module) -> list[ReluSite]:
    """The ReLUs of a steering network (``features`` then ``head``) with their neighbours."""
    if not (hasattr(model, "features") and hasattr(model, "head")):
        raise ReviveError(f"{type(model).__name__}: expected a steering network with "
                          "`features` and `head`")
    seq = [("features", i, m) for i, m in enumerate(model.features)] + \
          [("head", i, m) for i, m in enumerate(model.head)]
    sites = []
    for k, (part, i, m) in enumerate(seq):
        if not isinstance(m, nn.ReLU):
            continue
        prev = next((seq[j][2] for j in range(k - 1, -1, -1) if _weighted(seq[j][2])), None)
        if prev is None:
            raise ReviveError(f"{part}[{i}]: a ReLU with no layer before it")
        producer = prev[1] if isinstance(prev, SeparableConv2d) else prev
        if isinstance(producer, nn.Conv2d) and producer.groups != 1:
            raise ReviveError(f"{part}[{i}]: the layer before the ReLU is a grouped convolution")
        if producer.bias is None:
            raise ReviveError(f"{part}[{i}]: the layer before the ReLU has no bias")
        flattened, consumer = False, None
        for j in range(k + 1, len(seq)):
            nxt = seq[j][2]
            if isinstance(nxt, nn.Flatten):
                flattened = True
            elif _weighted(nxt):
                consumer = nxt
                break
            elif isinstance(nxt, nn.ReLU):
                raise ReviveError(f"{part}[{i}]: two ReLUs without a layer between them")
        if isinstance(consumer, nn.Conv2d) and consumer.groups != 1:
            raise ReviveError(f"{part}[{i}]: the layer after the ReLU is a grouped convolution")
        units = producer.out_features if isinstance(producer, nn.Linear) else producer.out_channels
        sites.append(ReluSite(f"{part}[{i}]", producer, consumer, flattened, units))
    return sites


class _Capture:
    """Keeps each producer's output (the pre-activation: the in-place ReLU overwrites it)."""

    def __init__(self, sites: list[ReluSite]) -> None:
        self.values: dict[int, torch.Tensor] = {}
        self.handles = [s.producer.register_forward_hook(self._hook(k))
                        for k, s in enumerate(sites)]

    def _hook(self, k: int):
        def hook(_m, _inp, out):
            self.values[k] = out.detach().clone()
        return hook

    def close(self) -> None:
        for h in self.handles:
            h.remove()


def _per_unit(z: torch.Tensor) -> torch.Tensor:
    """[N, C] or [N, C, H, W] -> [C, N*H*W]: every value a unit took on the batch."""
    if z.dim() == 2:
        return z.t()
    return z.transpose(0, 1).reshape(z.shape[1], -1)


@torch.no_grad()
def activity(model: nn.Module, batches: Iterable[torch.Tensor],
             sites: list[ReluSite] | None = None) -> list[torch.Tensor]:
    """Per site, the share of (frame, position) values on which each unit fires."""
    sites = sites if sites is not None else relu_sites(model)
    was_training = model.training
    model.eval()
    cap = _Capture(sites)
    on = [torch.zeros(s.units, dtype=torch.float64) for s in sites]
    n = [0] * len(sites)
    try:
        for x in batches:
            model(x)
            for k in range(len(sites)):
                v = _per_unit(cap.values[k])
                on[k] += (v > 0).sum(dim=1).double()
                n[k] += v.shape[1]
    finally:
        cap.close()
        model.train(was_training)
    return [o / max(1, c) for o, c in zip(on, n)]


def _consumer_columns(site: ReluSite, units: torch.Tensor) -> tuple[nn.Parameter, tuple]:
    """The consumer's weight entries that read ``units`` (set to zero to silence them)."""
    c = site.consumer
    if isinstance(c, nn.Linear):
        if site.flattened:
            per = c.in_features // site.units
            cols = (units[:, None] * per + torch.arange(per)[None, :]).reshape(-1)
        else:
            cols = units
        return c.weight, (slice(None), cols)
    if isinstance(c, SeparableConv2d):
        dw, pw = c[0], c[1]
        mult = dw.out_channels // dw.in_channels
        cols = (units[:, None] * mult + torch.arange(mult)[None, :]).reshape(-1)
        return pw.weight, (slice(None), cols)
    return c.weight, (slice(None), units)


@torch.no_grad()
def revive_dead_units(model: nn.Module, batches: list[torch.Tensor], *, threshold: float = 0.0,
                      generator: torch.Generator | None = None) -> ReviveReport:
    """Re-initialise every unit that fires on at most ``threshold`` of the sample's values.

    ``batches``: network inputs (normalised frames) to measure on. The network's output on them
    stays exactly what it was; the report lists what changed (for the optimiser state and a weight
    average)."""
    if not 0.0 <= threshold < 0.5:
        raise ReviveError(f"threshold: expected a share in [0, 0.5), found {threshold}")
    sites = relu_sites(model)
    act = activity(model, batches, sites)
    report = ReviveReport()
    revived: dict[int, torch.Tensor] = {}
    for k, (s, a) in enumerate(zip(sites, act)):
        dead = torch.nonzero(a <= threshold).view(-1)
        report.sites.append({"site": s.name, "units": s.units, "revived": int(len(dead)),
                             "mean_active": float(a.mean())})
        if len(dead) == 0:
            continue
        if s.consumer is None:
            raise ReviveError(f"{s.name}: dead units with no layer after them")
        w = s.producer.weight
        fan_in = int(torch.tensor(w.shape[1:]).prod())
        # He normal (torch 1.13's nn.init takes no generator)
        fresh = torch.randn((len(dead),) + tuple(w.shape[1:]), generator=generator,
                            dtype=w.dtype) * (2.0 / fan_in) ** 0.5
        w[dead] = fresh
        report.touched.append((w, (dead,)))
        revived[k] = dead
    # Silence them only now: a producer can be the consumer of the site before it.
    for k, dead in revived.items():
        p, idx = _consumer_columns(sites[k], dead)
        p[idx] = 0.0
        report.touched.append((p, idx))
    if revived:
        # Biases: the median pre-activation on the sample, so each new unit fires on about half.
        was_training = model.training
        model.eval()
        cap = _Capture(sites)
        vals: dict[int, list[torch.Tensor]] = {k: [] for k in revived}
        try:
            for x in batches[:4]:
                model(x)
                for k, dead in revived.items():
                    vals[k].append(_per_unit(cap.values[k])[dead])
        finally:
            cap.close()
            model.train(was_training)
        for k, dead in revived.items():
            z = torch.cat(vals[k], dim=1)
            b = sites[k].producer.bias
            b[dead] = -(z - b[dead][:, None]).median(dim=1).values
            report.touched.append((b, (dead,)))
    return report


@torch.no_grad()
def reset_optimizer_state(opt: torch.optim.Optimizer, report: ReviveReport) -> None:
    """Zero Adam's moments for the entries a revival changed (stale moments would kick them)."""
    for p, idx in report.touched:
        st = opt.state.get(p)
        if not st:
            continue
        for key in ("exp_avg", "exp_avg_sq"):
            if key in st:
                st[key][idx] = 0.0


@torch.no_grad()
def copy_touched(dst: nn.Module, src: nn.Module, report: ReviveReport) -> None:
    """Apply a revival of ``src`` to ``dst`` (a weight average of it: same layout)."""
    by_id = {id(p): q for p, q in zip(src.parameters(), dst.parameters())}
    for p, idx in report.touched:
        by_id[id(p)][idx] = p[idx]
