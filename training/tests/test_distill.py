"""Distillation from a mirror-symmetric teacher (--teacher-flip-average)."""
import json
from pathlib import Path

import torch

from dualdrive_training import train_steering

MODELS = Path(__file__).resolve().parents[2] / "models"


def test_the_flip_averaged_teacher_answers_a_mirrored_frame_with_the_negated_value():
    torch.manual_seed(0)
    teacher = train_steering.load_teacher(MODELS / "pilotnet.onnx")
    x = torch.randn(6, 1, 120, 160)
    with torch.no_grad():
        plain = train_steering.soft_label(teacher, x, flip_average=False)
        sym = train_steering.soft_label(teacher, x, flip_average=True)
        sym_mirrored = train_steering.soft_label(teacher, torch.flip(x, dims=[3]),
                                                 flip_average=True)
        assert torch.allclose(plain, teacher(x).view(-1))
        assert torch.allclose(sym_mirrored, -sym, atol=1e-6)
        assert not torch.allclose(plain, sym, atol=1e-6)  # the teacher itself is not symmetric


def test_teacher_flip_average_options_are_checked(tiny_dataset, tmp_path, capsys):
    common = ["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--epochs", "1",
              "--no-progress", "--out", str(tmp_path / "r")]
    assert train_steering.main(common + ["--teacher-flip-average"]) == 2
    assert "--teacher-flip-average: needs --teacher" in capsys.readouterr().err
    assert train_steering.main(common + ["--teacher", str(MODELS / "pilotnet.onnx"),
                                         "--teacher-flip-average", "--hint-weight", "0.1"]) == 2
    assert "--teacher-flip-average: not with --hint-weight" in capsys.readouterr().err
    out = tmp_path / "ok"
    assert train_steering.main(["--data", str(tiny_dataset), "--model", "pilotnet_modified",
                                "--out", str(out), "--epochs", "1", "--batch-size", "16",
                                "--max-steps-per-epoch", "2", "--no-progress",
                                "--teacher", str(MODELS / "pilotnet.onnx"),
                                "--teacher-flip-average"]) == 0
    assert json.loads((out / "metrics.json").read_text())["parameters"] == 303_180
