"""Hint distillation: the student's first dense layer learns to carry what the teacher's carries.

Distilling only the teacher's steering output gives the student one number of supervision per
frame. Both PilotNet variants flatten their convolution features into a first dense layer of 100
units (``head[1]``), so the teacher's 100 activations are a richer target: a linear adapter
(trained with the student, never exported) maps the student's 100 pre-activations onto the
teacher's activations (after its ReLU: what the teacher's next layer reads; about half of its
units are dead on our frames and carry nothing), and the loss adds their mean squared difference
relative to the activations' variance (FitNets, Romero et al. 2015, at the representation the
regression head reads). The exported
network is the plain student: the adapter only shapes the gradients of its convolution trunk.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch
from torch import nn

from .errors import DualdriveError


def first_dense(model: nn.Module) -> nn.Linear:
    """The first ``nn.Linear`` of ``model.head`` (both PilotNet variants: flatten -> 100 units)."""
    head = getattr(model, "head", None)
    if isinstance(head, nn.Sequential):
        for layer in head:
            if isinstance(layer, nn.Linear):
                return layer
    raise DualdriveError(f"{type(model).__name__}: --hint-weight needs a model whose 'head' "
                         "starts with a dense layer (PilotNet, modified PilotNet); found none")


class _Captured:
    value: torch.Tensor | None = None


@contextmanager
def capture_output(layer: nn.Module) -> Iterator[_Captured]:
    """Keep a copy of ``layer``'s output during the forward passes inside the block.

    A copy, because the next layer is an in-place ReLU that would overwrite the pre-activations."""
    box = _Captured()

    def hook(_module, _inputs, output):
        box.value = output.clone()

    handle = layer.register_forward_hook(hook)
    try:
        yield box
    finally:
        handle.remove()


class DenseHint(nn.Module):
    """The adapter (student units -> teacher units) and the relative hint loss."""

    def __init__(self, student: nn.Module, teacher: nn.Module) -> None:
        super().__init__()
        s_units = first_dense(student).out_features
        t_units = first_dense(teacher).out_features
        self.adapter = nn.Linear(s_units, t_units)

    @torch.no_grad()
    def fit(self, student_units: torch.Tensor, teacher_units: torch.Tensor) -> float:
        """Least-squares adapter for these samples (the start); returns the relative loss left.

        Fitted, not random: the hint then starts from what the student already carries of the
        teacher's units, and its gradients ask only for the rest."""
        ones = torch.ones(len(student_units), 1, dtype=student_units.dtype)
        design = torch.cat([student_units, ones], dim=1).double()
        solution = torch.linalg.lstsq(design, self.target(teacher_units).double()).solution
        self.adapter.weight.copy_(solution[:-1].T.to(self.adapter.weight.dtype))
        self.adapter.bias.copy_(solution[-1].to(self.adapter.bias.dtype))
        return float(self.loss(student_units, teacher_units))

    @staticmethod
    def target(teacher_units: torch.Tensor) -> torch.Tensor:
        """The teacher's activations (its pre-activations after the ReLU), detached."""
        return torch.relu(teacher_units.detach())

    def loss(self, student_units: torch.Tensor, teacher_units: torch.Tensor) -> torch.Tensor:
        """mean((A s - relu(t))^2) / var(relu(t)) over the batch: the share of the teacher's
        activation variance the student does not carry (1.0: no more than their mean)."""
        t = self.target(teacher_units)
        scale = (t - t.mean(0)).pow(2).mean().clamp_min(1e-12)
        return (self.adapter(student_units) - t).pow(2).mean() / scale
