"""Reviving dead ReLU units: the same function, live units, and a run with --revive-dead."""
import json
from pathlib import Path

import pytest
import torch

from dualdrive_training import train_steering
from dualdrive_training.models import PilotNet, PilotNetModified, count_parameters, init_weights
from dualdrive_training.revive import (ReviveError, activity, copy_touched, relu_sites,
                                       reset_optimizer_state, revive_dead_units)

MODELS = Path(__file__).resolve().parents[2] / "models"
DEAD = -1e4  # a bias no input overcomes: the unit never fires


def _killed_modified() -> PilotNetModified:
    """The paper's network with dead units before each kind of consumer."""
    torch.manual_seed(0)
    model = init_weights(PilotNetModified()).eval()
    with torch.no_grad():
        model.features[2].bias[:3] = DEAD      # 1x1 bottleneck -> a SeparableConv2d reads it
        model.features[12][1].bias[:2] = DEAD  # last conv -> Flatten -> the first dense layer
        model.head[1].bias[:10] = DEAD         # dense -> dense
        model.head[5].bias[:4] = DEAD          # the last hidden layer -> the output
    return model


def _sample(n_batches: int = 4, seed: int = 1) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(16, 1, 120, 160, generator=g) for _ in range(n_batches)]


def test_sites_pair_each_relu_with_the_layers_around_it():
    model = PilotNetModified()
    sites = relu_sites(model)
    assert [s.name for s in sites] == [f"features[{i}]" for i in (1, 3, 5, 7, 9, 11, 13)] + \
        [f"head[{i}]" for i in (2, 4, 6)]
    assert [s.units for s in sites] == [24, 12, 48, 36, 18, 64, 36, 100, 50, 10]
    flat = [s for s in sites if s.flattened]
    assert [s.name for s in flat] == ["features[13]"] and flat[0].consumer is model.head[1]
    assert sites[0].producer is model.features[0][1]  # a separable layer's pointwise half
    assert sites[1].consumer is model.features[4]
    assert len(relu_sites(PilotNet())) == 8


def test_revival_keeps_the_function_and_brings_every_dead_unit_back():
    model = _killed_modified()
    sample, held_out = _sample(), _sample(seed=2)
    before = [model(x) for x in sample]
    dead_before = [int((a == 0).sum()) for a in activity(model, sample)]
    assert dead_before[1] >= 3 and dead_before[6] >= 2 and dead_before[7] >= 10 \
        and dead_before[9] >= 4
    report = revive_dead_units(model, sample, generator=torch.Generator().manual_seed(0))
    assert report.revived == sum(dead_before)
    # exact on the frames it measured on (a unit silent there may fire on others: its share of
    # those is what --revive-threshold 0 bets on, and training corrects it)
    after = [model(x) for x in sample]
    for a, b in zip(before, after):
        assert torch.equal(a, b)
    assert [int((a == 0).sum()) for a in activity(model, sample)] == [0] * 10
    act = activity(model, held_out)
    for site, units in ((1, 3), (6, 2), (7, 10), (9, 4)):  # the killed ones fire again
        assert bool((act[site][:units] > 0).all())
    # the revived units fire on about half of the frames (their bias is the sample's median)
    assert 0.25 < float(act[7][:10].mean()) < 0.75
    assert 0.25 < float(act[1][:3].mean()) < 0.75
    assert count_parameters(model) == 303_180


def test_the_gradient_reaches_the_revived_units_outgoing_weights():
    model = _killed_modified().train()
    sample = _sample()
    revive_dead_units(model, sample, generator=torch.Generator().manual_seed(0))
    out_cols = model.head[3].weight[:, :10]  # what reads head[1]'s revived units: zero now
    assert float(out_cols.abs().max()) == 0.0
    model(sample[0]).pow(2).mean().backward()
    assert float(model.head[3].weight.grad[:, :10].abs().sum()) > 0
    pw = model.features[4][1]  # the SeparableConv2d after the bottleneck
    assert float(pw.weight[:, :3].abs().max()) == 0.0
    assert float(pw.weight.grad[:, :3].abs().sum()) > 0


def test_a_network_without_dead_units_is_left_as_it_is():
    model, sample = _killed_modified(), _sample()
    revive_dead_units(model, sample, generator=torch.Generator().manual_seed(0))
    state = {k: v.clone() for k, v in model.state_dict().items()}
    report = revive_dead_units(model, sample)  # every unit fires on this sample now
    assert report.revived == 0 and report.touched == []
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in state.items())


def test_optimizer_moments_and_the_weight_average_follow_a_revival():
    model = _killed_modified().train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sample = _sample()
    model(sample[0]).pow(2).mean().backward()
    opt.step()
    import copy
    average = copy.deepcopy(model)
    report = revive_dead_units(model, sample, generator=torch.Generator().manual_seed(0))
    reset_optimizer_state(opt, report)
    w = model.head[1].weight
    assert float(opt.state[w]["exp_avg"][:10].abs().max()) == 0.0
    assert float(opt.state[w]["exp_avg_sq"][:10].abs().max()) == 0.0
    copy_touched(average, model, report)
    assert torch.equal(average.head[1].weight[:10], w[:10])
    assert torch.equal(average.head[3].weight[:, :10], torch.zeros(50, 10))


def test_bad_input_names_the_problem():
    with pytest.raises(ReviveError, match="features"):
        relu_sites(torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.ReLU()))
    with pytest.raises(ReviveError, match=r"threshold: expected a share in \[0, 0.5\), found 0.7"):
        revive_dead_units(PilotNetModified(), _sample(1), threshold=0.7)


def test_training_with_revive_dead_exports_the_plain_network(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    argv = ["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--out", str(out),
            "--epochs", "1", "--batch-size", "16", "--max-steps-per-epoch", "4", "--no-progress",
            "--init", str(MODELS / "pilotnet_modified.onnx"), "--lr", "1e-4", "--ema-decay", "0.9",
            "--revive-dead", "--revive-every", "2"]
    assert train_steering.main(argv) == 0
    log = (out / "train.log").read_text()
    assert "--revive-dead at step 0: revived" in log
    assert "--revive-dead at step 2: revived" in log and "--revive-dead at step 4: revived" in log
    m = json.loads((out / "metrics.json").read_text())
    assert m["parameters"] == 303_180
    assert set(torch.load(out / "best.pt", map_location="cpu")["model"]) == \
        set(PilotNetModified().state_dict())


def test_revive_options_are_checked(tiny_dataset, tmp_path, capsys):
    common = ["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--epochs", "1",
              "--no-progress", "--out", str(tmp_path / "r")]
    assert train_steering.main(common + ["--revive-every", "10"]) == 2
    assert "--revive-every / --revive-threshold: need --revive-dead" in capsys.readouterr().err
    assert train_steering.main(common + ["--revive-dead", "--revive-every", "-1"]) == 2
    assert "--revive-every: expected steps >= 0, found -1" in capsys.readouterr().err
    assert train_steering.main(common + ["--revive-dead", "--revive-threshold", "0.5"]) == 2
    assert "--revive-threshold: expected a share in [0, 0.5), found 0.5" in capsys.readouterr().err
    assert train_steering.main(common + ["--revive-dead", "--train-batchnorm"]) == 2
    assert "--revive-dead: not supported with --train-batchnorm" in capsys.readouterr().err
