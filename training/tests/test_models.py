import torch

from dualdrive_training.detector import DetectorConfig, MobileNetSSD
from dualdrive_training.models import (PAPER_PARAMS, PilotNet, PilotNetModified,
                                       count_parameters, second_conv_output)


def test_pilotnet_parameter_count_matches_paper():
    assert count_parameters(PilotNet()) == 801_419 == PAPER_PARAMS["pilotnet"]


def test_modified_pilotnet_parameter_count_matches_paper():
    assert count_parameters(PilotNetModified()) == 303_180 == PAPER_PARAMS["pilotnet_modified"]


def test_layer_shapes_follow_the_paper_tables():
    x = torch.zeros(2, 1, 120, 160)
    shapes = []
    h = x
    for layer in PilotNet().features:
        h = layer(h)
        if isinstance(layer, torch.nn.Conv2d):
            shapes.append(tuple(h.shape[1:]))
    assert shapes == [(24, 58, 78), (36, 27, 37), (48, 12, 17), (64, 10, 15), (64, 8, 13)]
    m = PilotNetModified()
    assert m(x).shape == (2, 1)
    assert m.features(x).shape == (2, 36, 8, 10)  # flatten 2880
    # depthwise convs have no bias, pointwise ones do
    dw = [c for c in m.modules() if isinstance(c, torch.nn.Conv2d) and c.groups > 1]
    assert dw and all(c.bias is None for c in dw)


def test_second_conv_feature_maps():
    x = torch.zeros(1, 1, 120, 160)
    assert second_conv_output(PilotNet(), x).shape == (1, 36, 27, 37)
    assert second_conv_output(PilotNetModified(), x).shape == (1, 12, 60, 80)


def test_channels_last_gives_same_output():
    torch.manual_seed(0)
    m = PilotNetModified().eval()
    x = torch.randn(3, 1, 120, 160)
    ref = m(x)
    out = m.to(memory_format=torch.channels_last)(x.contiguous(memory_format=torch.channels_last))
    assert torch.allclose(ref, out, atol=1e-5)


def test_detector_outputs_match_anchor_count():
    m = MobileNetSSD(DetectorConfig()).eval()
    cls, reg = m(torch.zeros(1, 1, 120, 160))
    a = len(m.anchors)
    assert cls.shape == (1, a, 3) and reg.shape == (1, a, 4)
    assert a == sum(h * w * n for (h, w), n in zip(m.anchor_spec.feature_maps,
                                                  m.anchor_spec.anchors_per_location()))


def test_the_stem_ablation_adds_three_filters_and_starts_as_the_paper_network():
    from dualdrive_training.models import PilotNetModifiedStem4, widen_from

    torch.manual_seed(1)
    paper = PilotNetModified().eval()
    wide = PilotNetModifiedStem4().eval()
    assert count_parameters(wide) == 303_180 + 3 * 25 + 3 * 24  # 3 filters + their pointwise
    assert tuple(wide.features[0][0].weight.shape) == (4, 1, 5, 5)
    widen_from(paper, wide)
    x = torch.randn(3, 1, 120, 160)
    assert torch.allclose(paper(x), wide(x), atol=1e-6)
    # the new filters are not copies of the first one (they must see something else)
    filters = wide.features[0][0].weight[:, 0]
    assert all(not torch.allclose(filters[0], filters[k]) for k in range(1, 4))
    # ... and they take part once their pointwise weights move
    with torch.no_grad():
        wide.features[0][1].weight[:, 1:] += 0.1
    assert not torch.allclose(paper.features[:2](x), wide.features[:2](x), atol=1e-3)


def test_widening_needs_the_papers_one_filter_stem():
    import pytest

    from dualdrive_training.models import PilotNetModifiedStem4, widen_from

    with pytest.raises(ValueError, match="expected the paper's one-filter stem, found 4"):
        widen_from(PilotNetModifiedStem4(), PilotNetModifiedStem4())
