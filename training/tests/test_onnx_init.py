"""Shipped ONNX files back into PyTorch: fine-tuning and distillation start from models/."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dualdrive_training import train_steering
from dualdrive_training.detector import MobileNetSSD
from dualdrive_training.errors import CheckpointError
from dualdrive_training.models import build_steering_model
from dualdrive_training.onnx_init import load_onnx_weights

MODELS = Path(__file__).resolve().parents[2] / "models"


def _fixture(name, output):
    fx = MODELS / "fixtures"
    shape = json.loads((fx / "manifest.json").read_text())[name]["shapes"]["input"]
    x = torch.from_numpy(np.fromfile(fx / f"{name}.input.f32", "<f4").reshape(shape))
    return x, np.fromfile(fx / f"{name}.{output}.f32", "<f4")


@pytest.mark.parametrize("name", ["pilotnet", "pilotnet_modified"])
def test_shipped_steering_model_loads_and_reproduces_its_fixture(name):
    model = load_onnx_weights(build_steering_model(name), MODELS / f"{name}.onnx")
    x, ref = _fixture(name, "steering")
    with torch.no_grad():
        got = model.eval()(x).numpy().ravel()
    assert np.abs(got - ref).max() < 1e-5


def test_shipped_detector_loads_with_its_batchnorm_folded():
    model = load_onnx_weights(MobileNetSSD(), MODELS / "detector.onnx")
    x, ref = _fixture("detector", "cls_logits")
    with torch.no_grad():
        cls, _ = model.eval()(x)
    assert np.abs(cls.numpy().ravel() - ref).max() < 1e-4


def test_wrong_architecture_and_missing_file_are_named_errors(tmp_path):
    with pytest.raises(CheckpointError, match="another architecture"):
        load_onnx_weights(build_steering_model("pilotnet"), MODELS / "pilotnet_modified.onnx")
    from dualdrive_training.detector import DetectorConfig

    with pytest.raises(CheckpointError, match=r"layer 0 \(Conv\): weight shape expected"):
        load_onnx_weights(MobileNetSSD(DetectorConfig(width_mult=1.0)), MODELS / "detector.onnx")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_onnx_weights(build_steering_model("pilotnet"), tmp_path / "none.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(CheckpointError, match="cannot read ONNX model"):
        load_onnx_weights(build_steering_model("pilotnet"), bad)


def test_fine_tune_from_onnx_with_teacher_and_weight_average(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    argv = ["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--out", str(out),
            "--epochs", "1", "--batch-size", "32", "--max-steps-per-epoch", "2",
            "--no-progress", "--init", str(MODELS / "pilotnet_modified.onnx"),
            "--teacher", str(MODELS / "pilotnet.onnx"), "--distill-weight", "0.5",
            "--ema-decay", "0.9", "--lr", "1e-4"]
    assert train_steering.main(argv) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert np.isfinite(m["test"]["mse"])
    best = torch.load(out / "best.pt", map_location="cpu")["model"]
    last = torch.load(out / "last.pt", map_location="cpu")
    # best.pt holds the average (what was validated), last.pt the raw weights and the average
    for k in best:
        assert torch.equal(best[k], last["ema"][k])
    assert any(not torch.equal(best[k], last["model"][k]) for k in best)


def test_distillation_options_are_checked(tiny_dataset, tmp_path, capsys):
    common = ["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--epochs", "1",
              "--no-progress", "--out", str(tmp_path / "r")]
    assert train_steering.main(common + ["--ema-decay", "1.5"]) == 2
    assert "--ema-decay: expected a value in [0, 1)" in capsys.readouterr().err
    assert train_steering.main(common + ["--teacher", str(tmp_path / "none.onnx")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_detector_fine_tune_from_onnx_keeps_batchnorm_statistics(tiny_dataset, tmp_path):
    from dualdrive_training import train_detector

    out = tmp_path / "det"
    argv = ["--data", str(tiny_dataset), "--out", str(out), "--epochs", "1", "--batch-size", "8",
            "--max-steps-per-epoch", "2", "--no-progress", "--lr", "1e-4",
            "--init", str(MODELS / "detector.onnx")]
    assert train_detector.main(argv) == 0
    last = torch.load(out / "last.pt", map_location="cpu")["model"]
    means = [v for k, v in last.items() if k.endswith("running_mean")]
    assert means and all(torch.count_nonzero(v) == 0 for v in means)
    # without the freeze, training updates the (identity) statistics
    assert train_detector.main(argv[:3] + [str(tmp_path / "thawed")] + argv[4:]
                               + ["--freeze-bn", "no"]) == 0
    thawed = torch.load(tmp_path / "thawed" / "last.pt", map_location="cpu")["model"]
    assert any(torch.count_nonzero(v) > 0 for k, v in thawed.items()
               if k.endswith("running_mean"))


def test_detector_extra_training_data_joins_only_the_training_set(tiny_dataset, tmp_path):
    from dualdrive_training import train_detector
    from dualdrive_training.synthetic import make_tiny_dataset

    extra = make_tiny_dataset(tmp_path / "more", drives_per_condition=1, frames_per_drive=5,
                              seed=7)
    common = ["--data", str(tiny_dataset), "--epochs", "1", "--batch-size", "8",
              "--max-steps-per-epoch", "1", "--no-progress", "--empty-frame-share", "1.0"]
    assert train_detector.main(common + ["--out", str(tmp_path / "plain")]) == 0
    assert train_detector.main(common + ["--out", str(tmp_path / "more-run"),
                                         "--extra-train", str(extra)]) == 0
    plain = json.loads((tmp_path / "plain" / "metrics.json").read_text())
    more = json.loads((tmp_path / "more-run" / "metrics.json").read_text())
    n_extra = len((extra / "labels.csv").read_text().splitlines()) - 1
    assert more["frames"]["train"] == plain["frames"]["train"] + n_extra
    assert (more["frames"]["val"], more["frames"]["test"]) == (plain["frames"]["val"],
                                                               plain["frames"]["test"])
    assert more["extra_train"] == [str(extra)]
    assert more["dataset_content_sha256"] != plain["dataset_content_sha256"]
