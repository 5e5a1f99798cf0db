"""Steering networks from Jukić et al.: PilotNet and the modified (separable) PilotNet.

Both take a normalised grayscale frame of shape [N, 1, 120, 160] and return [N, 1], the steering
angle in [-1, 1] (unbounded linear output, as in the paper). Layer tables: shared/paper/NOTES.md.
"""
from __future__ import annotations

import torch
from torch import nn

INPUT_SHAPE = (1, 120, 160)  # C, H, W

#: Parameter counts printed in the paper (checked in the tests).
PAPER_PARAMS = {"pilotnet": 801_419, "pilotnet_modified": 303_180}


class PilotNet(nn.Module):
    """NVIDIA PilotNet with 'valid' padding, for a 1x120x160 input (801,419 parameters)."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(1, 24, 5, stride=2), nn.ReLU(inplace=True),
            nn.Conv2d(24, 36, 5, stride=2), nn.ReLU(inplace=True),
            nn.Conv2d(36, 48, 5, stride=2), nn.ReLU(inplace=True),
            nn.Conv2d(48, 64, 3), nn.ReLU(inplace=True),
            nn.Conv2d(64, 64, 3), nn.ReLU(inplace=True),
        )
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(64 * 8 * 13, 100), nn.ReLU(inplace=True),
            nn.Linear(100, 50), nn.ReLU(inplace=True),
            nn.Linear(50, 10), nn.ReLU(inplace=True),
            nn.Linear(10, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


class SeparableConv2d(nn.Sequential):
    """Keras SeparableConv2D: depthwise k x k (no bias) then pointwise 1x1 (with bias), 'same'.

    ``depth_multiplier`` is Keras' argument of the same name (depthwise filters per input channel);
    the paper's layers all use 1.
    """

    def __init__(self, cin: int, cout: int, k: int, stride: int,
                 depth_multiplier: int = 1) -> None:
        mid = cin * depth_multiplier
        super().__init__(
            nn.Conv2d(cin, mid, k, stride=stride, padding=k // 2, groups=cin, bias=False),
            nn.Conv2d(mid, cout, 1, bias=True),
        )


class PilotNetModified(nn.Module):
    """The paper's modified PilotNet: separable convs + 1x1 bottlenecks (303,180 parameters).

    ``stem_filters`` > 1 is an ablation, not the paper's network: the first SeparableConv2D gets
    that many 5x5 filters on the one-channel frame (Keras' depth_multiplier) instead of one. With
    one filter the first layer is rank one - its 24 channels are all functions of a single filtered
    60x80 image - and the ablation measures what that costs (4 filters: +147 parameters).
    """

    def __init__(self, stem_filters: int = 1) -> None:
        super().__init__()
        self.stem_filters = stem_filters
        self.features = nn.Sequential(
            SeparableConv2d(1, 24, 5, 2, depth_multiplier=stem_filters), nn.ReLU(inplace=True),
            nn.Conv2d(24, 12, 1), nn.ReLU(inplace=True),
            SeparableConv2d(12, 48, 5, 2), nn.ReLU(inplace=True),
            SeparableConv2d(48, 36, 5, 2), nn.ReLU(inplace=True),
            nn.Conv2d(36, 18, 1), nn.ReLU(inplace=True),
            SeparableConv2d(18, 64, 5, 2), nn.ReLU(inplace=True),
            SeparableConv2d(64, 36, 3, 1), nn.ReLU(inplace=True),
        )
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(36 * 8 * 10, 100), nn.ReLU(inplace=True),
            nn.Linear(100, 50), nn.ReLU(inplace=True),
            nn.Linear(50, 10), nn.ReLU(inplace=True),
            nn.Linear(10, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


class PilotNetModifiedStem4(PilotNetModified):
    """Ablation (not shipped, not the paper's): the modified PilotNet with 4 stem filters."""

    def __init__(self) -> None:
        super().__init__(stem_filters=4)


STEERING_MODELS = {"pilotnet": PilotNet, "pilotnet_modified": PilotNetModified,
                   "pilotnet_modified_stem4": PilotNetModifiedStem4}

#: Ablations widen a paper network; --init from the paper network's file goes through widen_from.
ABLATION_OF = {"pilotnet_modified_stem4": "pilotnet_modified"}


def widen_from(paper: PilotNetModified, wide: PilotNetModified) -> PilotNetModified:
    """``wide`` computing the same function as ``paper``, with its extra stem filters ready to learn.

    Every layer is copied; the stem's first filter is the paper network's, filter k is that filter
    turned k x 90 degrees (the same energy, other orientations), and the pointwise weights of the
    new filters are zero, so the output is unchanged until training moves them.
    """
    if paper.stem_filters != 1:
        raise ValueError(f"widen_from: expected the paper's one-filter stem, found "
                         f"{paper.stem_filters} filters")
    src = paper.state_dict()
    dst = wide.state_dict()
    for key, value in src.items():
        if dst[key].shape == value.shape:
            dst[key] = value.clone()
    depthwise = "features.0.0.weight"   # [filters, 1, 5, 5]
    pointwise = "features.0.1.weight"   # [24, filters, 1, 1]
    base = src[depthwise][0, 0]
    for k in range(wide.stem_filters):
        dst[depthwise][k, 0] = torch.rot90(base, k % 4)
    dst[pointwise].zero_()
    dst[pointwise][:, 0] = src[pointwise][:, 0]
    wide.load_state_dict(dst)
    return wide


def init_weights(model: nn.Module, bias: float = 0.01) -> nn.Module:
    """He (Kaiming) normal init for the ReLU layers and a small positive bias.

    PyTorch's default init (uniform, gain for leaky-ReLU a=sqrt(5)) let the 50- and 10-unit dense
    layers die on our data (every ReLU off -> a constant output) within the first epoch; with
    He init and bias 0.01 they stay alive. The output layer gets a small init (bias 0).
    """
    layers = [m for m in model.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    for m in layers[:-1]:
        nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
        if m.bias is not None:
            nn.init.constant_(m.bias, bias)
    out = layers[-1]
    nn.init.normal_(out.weight, std=0.01)
    nn.init.zeros_(out.bias)
    return model


def build_steering_model(name: str) -> nn.Module:
    """Return a freshly initialised steering model by its ONNX model name."""
    try:
        return init_weights(STEERING_MODELS[name]())
    except KeyError:
        raise ValueError(
            f"unknown steering model {name!r}; expected one of {sorted(STEERING_MODELS)}"
        ) from None


def second_conv_output(model: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Feature maps after the second convolution layer (+ReLU), as in the paper's Fig. 3.

    PilotNet: conv 24->36 (5x5/2). Modified: the 1x1 bottleneck 24->12 that follows the first
    separable conv (the second layer in the paper's table).
    """
    feats = model.features
    # Layer 0 conv, 1 relu, 2 conv, 3 relu in both models.
    return feats[:4](x)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
