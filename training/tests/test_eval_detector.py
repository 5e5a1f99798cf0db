"""brake-proc's second look, mirrored in Python, and the evaluation command that scores it."""
import json
from pathlib import Path

import pytest
import torch

from dualdrive_training.detector import (SECOND_LOOK, add_second_look, crop_to_input,
                                         window_pixels)
from dualdrive_training.eval_detector import main as eval_main

MODELS = Path(__file__).resolve().parents[2] / "models"


def test_window_pixels_match_brake_proc():
    # The same cases as inference/src/prep.rs region_pixels_truncate_like_python_and_snap_back.
    assert window_pixels(SECOND_LOOK, 160, 120) == (30, 24, 130, 99)
    assert window_pixels((0.5, 0.5, 0.501, 0.501), 10, 10) == (5, 5, 6, 6)
    assert window_pixels((0.0, 0.0, 1.0, 1.0), 7, 3) == (0, 0, 7, 3)


def test_crop_is_resized_like_brake_proc():
    # prep.rs a_region_is_resized_as_a_crop_of_the_frame: the right half of a 4x1 row, 2x.
    row = torch.tensor([[[[0.0, 100.0, 200.0, 40.0]]]])
    zoomed, window = crop_to_input(torch.cat([row, row], dim=2), (0.5, 0.0, 1.0, 1.0))
    assert window == (0.5, 0.0, 1.0, 1.0)
    # Output is 2x4 again: the two columns (200, 40) stretched over four.
    assert torch.allclose(zoomed[0, 0, 0], torch.tensor([200.0, 160.0, 80.0, 40.0]))


def test_crop_is_resized_to_the_model_input_like_brake_proc():
    # a detector with --input-scale: the window goes straight to the model's input size
    row = torch.tensor([[[[0.0, 100.0, 200.0, 40.0]]]])
    zoomed, window = crop_to_input(torch.cat([row, row], dim=2), (0.5, 0.0, 1.0, 1.0),
                                   size=(2, 8))
    assert window == (0.5, 0.0, 1.0, 1.0) and zoomed.shape[-2:] == (2, 8)
    # two columns (200, 40) over eight, half-pixel: 200 at the left edge, 40 at the right
    assert torch.allclose(zoomed[0, 0, 0], torch.tensor(
        [200.0, 200.0, 180.0, 140.0, 100.0, 60.0, 40.0, 40.0]))


def box(score, xyxy, label=1):
    return score, xyxy, label


def dets(*items):
    return {"scores": torch.tensor([i[0] for i in items]),
            "boxes": torch.tensor([i[1] for i in items]).reshape(-1, 4),
            "labels": torch.tensor([i[2] for i in items], dtype=torch.long)}


def test_second_look_fuses_like_brake_proc():
    # detect.rs a_second_look_maps_its_boxes_into_the_frame_and_fuses_with_the_first.
    window = (0.25, 0.2, 0.75, 0.7)
    full = dets(box(0.9, [0.3, 0.6, 0.7, 0.95]), box(0.55, [0.45, 0.40, 0.55, 0.50]))
    zoomed = dets(box(0.8, [0.4, 0.4, 0.6, 0.6]), box(0.7, [0.1, 0.1, 0.2, 0.2], 2),
                  box(0.95, [0.1, 0.8, 0.9, 1.0]))
    for merged in (True, False):
        out = add_second_look(full, zoomed, window, merged=merged)
        assert out["scores"].tolist() == pytest.approx([0.9, 0.8, 0.7])
        assert torch.allclose(out["boxes"][1], torch.tensor([0.45, 0.4, 0.55, 0.5]))
        assert torch.allclose(out["boxes"][2], torch.tensor([0.3, 0.25, 0.35, 0.3]))
        assert out["labels"].tolist() == [1, 1, 2]


def test_second_look_box_needs_the_first_looks_support_like_brake_proc():
    # detect.rs a_second_look_box_joins_only_where_the_first_look_saw_something.
    window = (0.25, 0.2, 0.75, 0.7)
    zoomed = dets(box(0.8, [0.4, 0.4, 0.6, 0.6]), box(0.74, [0.2, 0.5, 0.8, 0.9]))
    none = dets()
    support = dets(box(0.2, [0.44, 0.41, 0.54, 0.52]), box(0.05, [0.35, 0.45, 0.65, 0.65]))
    out = add_second_look(none, zoomed, window, support=support, support_score=0.1)
    assert out["scores"].tolist() == pytest.approx([0.8])
    assert torch.allclose(out["boxes"][0], torch.tensor([0.45, 0.4, 0.55, 0.5]))
    shifted = dets(box(0.2, [0.5, 0.45, 0.6, 0.55]))
    out = add_second_look(none, zoomed, window, support=shifted, support_score=0.1)
    assert len(out["scores"]) == 0
    out = add_second_look(none, zoomed, window, support=None, support_score=0.0)
    assert len(out["scores"]) == 2


def test_evaluation_command_scores_three_readings(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "eval.json"
    rc = eval_main(["--model", str(MODELS / "detector.onnx"), "--data", str(tiny_dataset),
                    "--cache-dir", str(tmp_path / "cache"), "--thresholds", "0.3,0.5",
                    "--threads", "1", "--out", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["second_look_window"] == list(SECOND_LOOK) and r["test_frames"] > 0
    assert r["second_look_support"] == 0.1
    for way in ("per_class", "merged", "second_look"):
        assert set(r[way]) == {"0.30", "0.50"}
        assert "in_lane_40m_recall" in r[way]["0.50"]
    assert "| second_look | 0.50 |" in capsys.readouterr().out


def test_evaluation_command_names_bad_input(tmp_path, capsys):
    with pytest.raises(SystemExit):
        eval_main(["--model", "x.onnx", "--data", str(tmp_path), "--second-look", "0.5,0.2,0.4,0.8"])
    assert "--second-look is 0.5,0.2,0.4,0.8" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        eval_main(["--model", "x.onnx", "--data", str(tmp_path), "--second-look-support", "1.5"])
    assert "--second-look-support is 1.5, expected a score in [0, 1]" in capsys.readouterr().err
    assert eval_main(["--model", str(tmp_path / "missing.onnx"), "--data", str(tmp_path)]) == 2
    assert "missing.onnx: ONNX file does not exist" in capsys.readouterr().err
