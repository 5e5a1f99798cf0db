"""Hint distillation: the adapter fit, the pre-activation capture and a run with --hint-weight."""
import json
import re
from pathlib import Path

import pytest
import torch

from dualdrive_training import train_steering
from dualdrive_training.errors import DualdriveError
from dualdrive_training.hints import DenseHint, capture_output, first_dense
from dualdrive_training.models import PilotNet, PilotNetModified

MODELS = Path(__file__).resolve().parents[2] / "models"


def test_fit_recovers_a_linear_map_and_unrelated_units_score_about_one():
    torch.manual_seed(0)
    hint = DenseHint(PilotNetModified(), PilotNet())
    s = torch.randn(2000, 100)
    w, b = torch.randn(100, 100), torch.full((100,), 60.0)  # positive: the ReLU passes them
    assert hint.fit(s, s @ w + b) < 1e-6
    assert torch.allclose(hint.adapter(s[:5]), s[:5] @ w + b, atol=1e-3)
    # the target is the teacher's activations: a dead unit (always < 0) is nothing to match
    dead = s @ w + b
    dead[:, :50] = -1.0 - dead[:, :50].abs()
    assert hint.fit(s, dead) < 1e-6
    # teacher units the student does not carry: no better than their mean (held out: ~1)
    unrelated = torch.randn(2000, 100) + 5.0
    assert 0.8 < hint.fit(s[:1000], unrelated[:1000]) < 0.95  # 101 fitted of 1000
    assert float(hint.loss(s[1000:], unrelated[1000:])) == pytest.approx(1.1, rel=0.1)


def test_capture_keeps_the_pre_activations_the_inplace_relu_overwrites():
    torch.manual_seed(0)
    model = PilotNetModified().eval()
    x = torch.randn(4, 1, 120, 160)
    plain = model(x)
    layer = first_dense(model)
    with capture_output(layer) as units:
        out = model(x)
    assert units.value.shape == (4, 100)
    assert (units.value < 0).any()  # before the ReLU
    assert torch.equal(out, plain)
    assert not layer._forward_hooks  # removed after the block


def test_hint_loss_reaches_the_convolution_trunk():
    torch.manual_seed(0)
    student, teacher = PilotNetModified(), PilotNet().eval()
    hint = DenseHint(student, teacher)
    x = torch.randn(8, 1, 120, 160)
    with capture_output(first_dense(student)) as su:
        student(x)
    with torch.no_grad(), capture_output(first_dense(teacher)) as tu:
        teacher(x)
    hint.loss(su.value, tu.value).backward()
    stem = student.features[0][0].weight
    assert stem.grad is not None and stem.grad.abs().sum() > 0


def test_first_dense_names_the_problem_for_a_model_without_a_head():
    with pytest.raises(DualdriveError, match="head"):
        first_dense(torch.nn.Sequential(torch.nn.Linear(2, 2)))


def test_training_with_hints_exports_the_plain_network_and_resumes(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--out", str(out),
            "--epochs", "1", "--batch-size", "32", "--max-steps-per-epoch", "2", "--no-progress",
            "--init", str(MODELS / "pilotnet_modified.onnx"),
            "--teacher", str(MODELS / "pilotnet.onnx"), "--hint-weight", "0.001", "--lr", "1e-4"]
    assert train_steering.main(argv) == 0
    log = (out / "train.log").read_text()
    assert "relative hint loss at the start" in log
    assert re.search(r"epoch 1: train .* hint \d+\.\d+", log)
    m = json.loads((out / "metrics.json").read_text())
    assert m["parameters"] == 303_180  # the adapter is not part of the network
    last = torch.load(out / "last.pt", map_location="cpu")
    assert set(last["hint_adapter"]) == {"adapter.weight", "adapter.bias"}
    assert set(torch.load(out / "best.pt", map_location="cpu")["model"]) == \
        set(PilotNetModified().state_dict())
    resumed = argv[:argv.index("--epochs") + 1] + ["2"] + argv[argv.index("--epochs") + 2:]
    assert train_steering.main(resumed + ["--resume"]) == 0
    assert len((out / "log.csv").read_text().splitlines()) == 3
    # a hint run resumed without the flag would silently drop the adapter: refused, named
    plain = [a for a in resumed if a not in ("--hint-weight", "0.001")]
    assert train_steering.main(plain + ["--resume"]) == 2
    assert "trained with --hint-weight; resume it with the flag" in capsys.readouterr().err


def test_hint_weight_falls_linearly_to_zero_at_hint_until():
    at = train_steering.hint_weight_at
    assert [at(0.2, None, p) for p in (0.0, 0.5, 1.0)] == [0.2, 0.2, 0.2]
    assert at(0.2, 0.5, 0.0) == pytest.approx(0.2)
    assert at(0.2, 0.5, 0.25) == pytest.approx(0.1)
    assert at(0.2, 0.5, 0.5) == 0.0
    assert at(0.2, 0.5, 0.9) == 0.0  # stays off: never negative
    assert at(0.2, 1.0, 1.0) == 0.0


def test_hint_options_are_checked(tiny_dataset, tmp_path, capsys):
    common = ["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--epochs", "1",
              "--no-progress", "--out", str(tmp_path / "r")]
    assert train_steering.main(common + ["--hint-weight", "0.1"]) == 2
    assert "--hint-weight: needs --teacher" in capsys.readouterr().err
    assert train_steering.main(common + ["--teacher", str(MODELS / "pilotnet.onnx"),
                                         "--hint-weight", "-1"]) == 2
    assert "--hint-weight: expected a value >= 0, found -1" in capsys.readouterr().err
    for bad in ("0", "1.5"):
        assert train_steering.main(common + ["--teacher", str(MODELS / "pilotnet.onnx"),
                                             "--hint-weight", "0.1", "--hint-until", bad]) == 2
        assert f"--hint-until: expected a fraction of the schedule in (0, 1], found {float(bad)}" \
            in capsys.readouterr().err
    assert train_steering.main(common + ["--hint-until", "0.5"]) == 2
    assert "--hint-until: needs --hint-weight" in capsys.readouterr().err
