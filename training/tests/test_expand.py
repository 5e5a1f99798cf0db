"""--expand-dense / --expand-pointwise: factor pairs while training, multiplied back (expand.py)."""
import json
from pathlib import Path

import pytest
import torch

from dualdrive_training import train_steering
from dualdrive_training.expand import (ExpandedLinear, ExpandedPointwise, ExpansionError,
                                       LinearExpansion)
from dualdrive_training.models import (PAPER_PARAMS, PilotNet, PilotNetModified,
                                       count_parameters, init_weights)

from test_train_export import _check_onnx, _parity

MODELS = Path(__file__).resolve().parents[2] / "models"


def _inputs(n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 1, 120, 160, generator=g)


def _plain(seed=0):
    torch.manual_seed(seed)
    return init_weights(PilotNetModified()).eval()


def test_expansion_starts_as_the_same_function_and_folds_to_the_paper_network():
    plain = _plain()
    x = _inputs(6, 1)
    with torch.no_grad():
        ref = plain(x)
    for dense, pointwise in [(1, 0), (4, 0), (4, 2)]:
        m = LinearExpansion(plain, dense, pointwise).eval()
        assert count_parameters(m) > count_parameters(plain)
        with torch.no_grad():
            assert (m(x) - ref).abs().max() < 1e-5
            folded = m.fold()
            assert (folded(x) - ref).abs().max() < 1e-5
        assert type(folded) is PilotNetModified
        assert count_parameters(folded) == PAPER_PARAMS["pilotnet_modified"]
        assert set(folded.state_dict()) == set(plain.state_dict())
        assert all(not q.requires_grad for q in folded.parameters())


def test_which_layers_are_expanded():
    m = LinearExpansion(_plain(), 2, 2)
    # the four dense layers and the 1x1 convolutions on the 15x20 and 8x10 maps, not the
    # pointwise / bottleneck convolutions on the 60x80 and 30x40 maps (the cost, see expand.py)
    assert m.expanded == ["features.6.1", "features.8", "features.10.1", "features.12.1",
                          "head.1", "head.3", "head.5", "head.7"]
    assert isinstance(m.net.features[8], ExpandedPointwise)
    assert isinstance(m.net.head[1], ExpandedLinear)
    assert m.net.head[1].a.shape == (200, 2880) and m.net.head[1].b.shape == (100, 200)
    assert isinstance(m.net.features[2], torch.nn.Conv2d)  # 60x80: left as it is
    dense_only = LinearExpansion(_plain(), 3)
    assert dense_only.expanded == ["head.1", "head.3", "head.5", "head.7"]
    # PilotNet has no 1x1 convolution: its dense layers only
    assert LinearExpansion(PilotNet(), 2, 2).expanded == ["head.1", "head.3", "head.5", "head.7"]


def test_trained_factors_fold_exactly_and_the_extra_width_learns():
    plain = _plain()
    m = LinearExpansion(plain, 4, 2)
    a0 = m.net.head[1].a.detach().clone()
    b0 = m.net.head[1].b.detach().clone()
    assert torch.count_nonzero(b0[:, 100:]) == 0  # the extra columns start at zero...
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    m.train()
    for s in range(3):
        x = _inputs(8, 10 + s)
        y = torch.linspace(-0.5, 0.5, 8).view(-1, 1)
        loss = torch.nn.functional.mse_loss(m(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    b1 = m.net.head[1].b.detach()
    a1 = m.net.head[1].a.detach()
    assert torch.count_nonzero(b1[:, 100:]) > 0  # ...and take part from the first steps
    assert (a1[100:] - a0[100:]).abs().max() > 0
    assert (b1[:, :100] - b0[:, :100]).abs().max() > 0
    x = _inputs(5, 99)
    with torch.no_grad():
        assert (m.eval()(x) - m.fold()(x)).abs().max() < 1e-5
        # the fold is not the starting network any more
        assert (m.fold()(x) - plain(x)).abs().max() > 1e-4


def test_bad_rates_name_the_problem():
    with pytest.raises(ExpansionError, match="dense expansion rate: expected an integer >= 1, "
                                             "found 0"):
        LinearExpansion(_plain(), 0)
    with pytest.raises(ExpansionError, match="pointwise expansion rate: expected an integer "
                                             ">= 0 .*found -1"):
        LinearExpansion(_plain(), 2, -1)
    with pytest.raises(ExpansionError, match="no dense layer"):
        LinearExpansion(torch.nn.Sequential(torch.nn.Conv2d(1, 2, 3)), 2)


def test_training_with_expansion_exports_the_plain_network(tiny_dataset, tmp_path, capsys):
    out, export = tmp_path / "run", tmp_path / "export"
    argv = ["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--out", str(out),
            "--epochs", "2", "--batch-size", "16", "--max-steps-per-epoch", "3", "--no-progress",
            "--init", str(MODELS / "pilotnet_modified.onnx"), "--lr", "1e-4", "--ema-decay", "0.9",
            "--teacher", str(MODELS / "pilotnet.onnx"), "--expand-dense", "2",
            "--expand-pointwise", "2", "--export-dir", str(export)]
    assert train_steering.main(argv) == 0
    log = (out / "train.log").read_text()
    assert "--expand-dense 2 --expand-pointwise 2: features.6.1" in log
    m = json.loads((out / "metrics.json").read_text())
    assert m["parameters"] == PAPER_PARAMS["pilotnet_modified"]
    assert set(torch.load(out / "best.pt", map_location="cpu")["model"]) == \
        set(PilotNetModified().state_dict())
    last = torch.load(out / "last.pt", map_location="cpu")
    assert last["expand"] == [2, 2] and "net.head.1.a" in last["model"]
    _check_onnx(export / "pilotnet_modified.onnx", "pilotnet_modified", ["steering"])
    _parity(export, "pilotnet_modified", ["steering"])
    # resuming takes the factors back; other rates are refused by name
    more = argv[:argv.index("--epochs")] + ["--epochs", "3"] + argv[argv.index("--epochs") + 2:]
    assert train_steering.main(more + ["--resume"]) == 0
    assert "resumed from" in (out / "train.log").read_text()
    other = list(more)
    other[other.index("--expand-pointwise") + 1] = "0"
    assert train_steering.main(other + ["--resume"]) == 2
    assert "trained with --expand-dense 2 --expand-pointwise 2; resume it with the same rates" in \
        capsys.readouterr().err


def test_expansion_options_are_checked(tiny_dataset, tmp_path, capsys):
    common = ["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--epochs", "1",
              "--no-progress", "--out", str(tmp_path / "r")]
    assert train_steering.main(common + ["--expand-pointwise", "2"]) == 2
    assert "--expand-pointwise: needs --expand-dense" in capsys.readouterr().err
    assert train_steering.main(common + ["--expand-dense", "-2"]) == 2
    assert "expected rates >= 0, found -2 / 0" in capsys.readouterr().err
    assert train_steering.main(common + ["--expand-dense", "2", "--revive-dead"]) == 2
    assert "--expand-dense: not supported with --revive-dead" in capsys.readouterr().err
    assert train_steering.main(common + ["--expand-dense", "2", "--train-batchnorm"]) == 2
    assert "--expand-dense: not supported with --train-batchnorm" in capsys.readouterr().err
