"""A few training steps, export, metadata, fixtures and torch-vs-ONNX parity (the CI smoke test)."""
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from dualdrive_training import train_detector, train_steering
from dualdrive_training.detector import MobileNetSSD
from dualdrive_training.export import onnxruntime_outputs, read_metadata
from dualdrive_training.make_test_models import main as make_test_models

MODELS = Path(__file__).resolve().parents[2] / "models"

STEERING_KEYS = {"dualdrive.task", "dualdrive.model_name", "dualdrive.input_layout",
                 "dualdrive.input_shape", "dualdrive.input_color", "dualdrive.input_resize",
                 "dualdrive.input_mean", "dualdrive.input_std", "dualdrive.dataset_sha256",
                 "dualdrive.dataset_content_sha256", "dualdrive.test_metrics"}
DETECTOR_KEYS = STEERING_KEYS | {"dualdrive.classes", "dualdrive.anchors",
                                 "dualdrive.box_coder_weights", "dualdrive.score_activation"}


def _check_onnx(path, name, outputs, input_hw=(120, 160)):
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto)
    assert proto.opset_import[0].version >= 13
    (inp,) = proto.graph.input
    assert inp.name == "input"
    assert [d.dim_value for d in inp.type.tensor_type.shape.dim] == [1, 1, *input_hw]
    assert [o.name for o in proto.graph.output] == list(outputs)
    meta = read_metadata(path)
    assert meta["dualdrive.model_name"] == name
    assert meta["dualdrive.input_layout"] == "NCHW"
    assert meta["dualdrive.input_shape"] == ",".join(map(str, [1, 1, *input_hw]))
    json.loads(meta["dualdrive.test_metrics"])
    return meta


def _parity(models_dir, name, outputs, input_hw=(120, 160)):
    fx = models_dir / "fixtures"
    x = torch.from_numpy(np.fromfile(fx / f"{name}.input.f32", "<f4").reshape(1, 1, *input_hw))
    got = onnxruntime_outputs(models_dir / f"{name}.onnx", x)
    if got is None:
        pytest.skip("onnxruntime not installed (the Rust golden test checks parity with tract)")
    for o, g in zip(outputs, got):
        ref = np.fromfile(fx / f"{name}.{o}.f32", "<f4")
        assert ref.size == g.size
        assert np.abs(ref - g.ravel()).max() < 1e-4


@pytest.mark.parametrize("model", ["pilotnet", "pilotnet_modified"])
def test_train_steering_few_steps_export_and_resume(tiny_dataset, tmp_path, model):
    out = tmp_path / "run"
    models = tmp_path / "models"
    argv = ["--data", str(tiny_dataset), "--model", model, "--out", str(out), "--epochs", "2",
            "--batch-size", "32", "--max-steps-per-epoch", "2", "--no-progress",
            "--export-dir", str(models)]
    assert train_steering.main(argv) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["epochs_run"] == 2 and np.isfinite(m["test"]["mse"])
    assert len(m["test"]["per_condition"]) >= 1
    assert (out / "curves.png").stat().st_size > 0
    assert len((out / "log.csv").read_text().splitlines()) == 3
    meta = _check_onnx(models / f"{model}.onnx", model, ["steering"])
    assert STEERING_KEYS <= set(meta)
    assert meta["dualdrive.task"] == "steering"
    assert meta["dualdrive.dataset_content_sha256"] == m["dataset_content_sha256"]
    assert len(m["dataset_content_sha256"]) == 64
    assert m["dataset_content_sha256"] != m["dataset_sha256"]
    assert json.loads(meta["dualdrive.test_metrics"])["mse"] == pytest.approx(m["test"]["mse"])
    _parity(models, model, ["steering"])
    # resume: one more epoch continues the log
    assert train_steering.main(argv[:7] + ["3"] + argv[8:] + ["--resume"]) == 0
    assert len((out / "log.csv").read_text().splitlines()) == 4


def test_extra_training_data_joins_only_the_training_set(tiny_dataset, tmp_path):
    from dualdrive_training.synthetic import make_tiny_dataset

    extra = make_tiny_dataset(tmp_path / "onpolicy", drives_per_condition=1, frames_per_drive=5,
                              seed=7)
    common = ["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--epochs", "1",
              "--batch-size", "32", "--max-steps-per-epoch", "1", "--no-progress"]
    assert train_steering.main(common + ["--out", str(tmp_path / "plain")]) == 0
    assert train_steering.main(common + ["--out", str(tmp_path / "more"),
                                         "--extra-train", str(extra)]) == 0
    plain = json.loads((tmp_path / "plain" / "metrics.json").read_text())
    more = json.loads((tmp_path / "more" / "metrics.json").read_text())
    n_extra = len((extra / "labels.csv").read_text().splitlines()) - 1
    assert more["frames"]["train"] == plain["frames"]["train"] + n_extra
    assert more["frames"]["val"] == plain["frames"]["val"]
    assert more["frames"]["test"] == plain["frames"]["test"]
    assert more["extra_train"] == [str(extra)]
    assert more["dataset_sha256"] != plain["dataset_sha256"]


def test_resume_without_checkpoint_is_a_clear_error(tiny_dataset, tmp_path, capsys):
    rc = train_steering.main(["--data", str(tiny_dataset), "--model", "pilotnet", "--out",
                              str(tmp_path / "nothing"), "--resume", "--no-progress"])
    assert rc == 2
    assert "checkpoint does not exist" in capsys.readouterr().err


def test_train_detector_few_steps_and_export(tiny_dataset, tmp_path):
    out = tmp_path / "det"
    models = tmp_path / "models"
    argv = ["--data", str(tiny_dataset), "--out", str(out), "--epochs", "1", "--batch-size", "16",
            "--max-steps-per-epoch", "2", "--no-progress", "--export-dir", str(models)]
    assert train_detector.main(argv) == 0
    meta = _check_onnx(models / "detector.onnx", "detector", ["cls_logits", "bbox_regression"])
    assert DETECTOR_KEYS <= set(meta)
    detector_metrics = json.loads((out / "metrics.json").read_text())
    assert meta["dualdrive.dataset_content_sha256"] == detector_metrics["dataset_content_sha256"]
    assert meta["dualdrive.classes"] == "background,car,truck"
    assert meta["dualdrive.box_coder_weights"] == "10,10,5,5"
    assert meta["dualdrive.score_activation"] == "softmax"
    spec = json.loads(meta["dualdrive.anchors"])
    assert set(spec) == {"feature_maps", "scales", "aspect_ratios", "clip"}
    anchors = np.fromfile(models / "fixtures" / "detector.anchors.f32", "<f4").reshape(-1, 4)
    assert anchors.shape[0] == sum(h * w * (2 + 2 * len(ar)) for (h, w), ar in
                                   zip(spec["feature_maps"], spec["aspect_ratios"]))
    _parity(models, "detector", ["cls_logits", "bbox_regression"])
    # --init from our own checkpoint loads every tensor
    loaded, skipped = train_detector.init_from(MobileNetSSD(), out / "best.pt")
    assert loaded > 0 and skipped == 0


def test_make_test_models_writes_all_three(tmp_path):
    assert make_test_models(["--models-dir", str(tmp_path)]) == 0
    for name in ("pilotnet", "pilotnet_modified"):
        _check_onnx(tmp_path / f"{name}.onnx", name, ["steering"])
        _parity(tmp_path, name, ["steering"])
    _check_onnx(tmp_path / "detector.onnx", "detector", ["cls_logits", "bbox_regression"])
    _parity(tmp_path, "detector", ["cls_logits", "bbox_regression"])
    man = json.loads((tmp_path / "fixtures" / "manifest.json").read_text())
    assert set(man) == {"pilotnet", "pilotnet_modified", "detector"}
    assert (tmp_path / "fixtures" / "README.md").is_file()


def test_feature_maps_png(tiny_dataset, tmp_path):
    from dualdrive_training.featuremaps import main as fm

    out = tmp_path / "fm.png"
    assert fm(["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--out", str(out),
               "--maps", "4"]) == 0
    assert out.stat().st_size > 1000


def test_oversample_in_lane_repeats_only_frames_with_a_near_in_lane_vehicle():
    t = lambda lane, dist: {"in_lane": torch.tensor(lane, dtype=torch.bool),  # noqa: E731
                            "distance": torch.tensor(dist, dtype=torch.float32)}
    targets = [t([True], [12.0]), t([False], [5.0]), t([True], [60.0]), t([], [])]
    idx = np.arange(4)
    assert train_detector.oversample_in_lane(idx, targets, 1).tolist() == [0, 1, 2, 3]
    assert train_detector.oversample_in_lane(idx, targets, 3).tolist() == [0, 0, 0, 1, 2, 3]


def test_detector_ignore_zone_and_in_lane_oversampling_run(tiny_dataset, tmp_path):
    out = tmp_path / "det"
    argv = ["--data", str(tiny_dataset), "--out", str(out), "--epochs", "1", "--batch-size", "16",
            "--max-steps-per-epoch", "2", "--no-progress", "--neg-iou", "0.4",
            "--oversample-in-lane", "3"]
    assert train_detector.main(argv) == 0
    m = json.loads((out / "metrics.json").read_text())
    for t in ("0.5", "0.7"):
        p = m["test"]["at_thresholds"][t]
        assert {"in_lane_40m_precision", "in_lane_40m_precision_there"} <= set(p)
    assert "frames repeated 3x" in (out / "train.log").read_text()


def test_select_by_val_mae_is_recorded_in_best_checkpoint(tiny_dataset, tmp_path):
    out = tmp_path / "mae"
    argv = ["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--out", str(out),
            "--epochs", "2", "--batch-size", "32", "--max-steps-per-epoch", "1", "--no-progress",
            "--select-by", "val_mae"]
    assert train_steering.main(argv) == 0
    best = torch.load(out / "best.pt", map_location="cpu")
    assert best["selected_by"] == "val_mae"
    rows = (out / "log.csv").read_text().splitlines()[1:]
    maes = [float(r.split(",")[3]) for r in rows]
    assert best["val_mae"] == pytest.approx(min(maes), abs=1e-5)


def test_detector_trains_on_the_second_look_view(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "det"
    argv = ["--data", str(tiny_dataset), "--out", str(out), "--epochs", "1", "--batch-size", "16",
            "--max-steps-per-epoch", "2", "--no-progress", "--window-share", "0.5",
            "--window", "0.2,0.2,0.8,0.8"]
    assert train_detector.main(argv) == 0
    assert "'window_share': 0.5" in (out / "train.log").read_text()
    for flag, value, said in (("--window-share", "1.5", "outside [0, 1]"),
                              ("--window", "0.8,0.2,0.2,0.8", "X1 < X2"),
                              ("--window", "0.2,0.2,0.8", "X1 < X2")):
        with pytest.raises(SystemExit):
            train_detector.main(["--data", str(tiny_dataset), "--out", str(out), flag, value])
        err = capsys.readouterr().err
        assert flag in err and said in err


def test_detector_at_an_input_scale_starts_from_the_shipped_file_and_exports_its_size(
        tiny_dataset, tmp_path, capsys):
    from dualdrive_training.eval_detector import main as eval_main
    from dualdrive_training.onnx_init import onnx_input_hw

    out, models = tmp_path / "det", tmp_path / "models"
    # a detector file at the frame's own size (as shipped before session 13)
    common = ["--data", str(tiny_dataset), "--epochs", "1", "--batch-size", "8",
              "--max-steps-per-epoch", "1", "--no-progress"]
    assert train_detector.main(common + ["--out", str(tmp_path / "base-run"),
                                         "--export-dir", str(tmp_path / "base")]) == 0
    base = tmp_path / "base" / "detector.onnx"
    argv = common + ["--out", str(out), "--input-scale", "1.6", "--init", str(base),
                     "--export-dir", str(models)]
    assert train_detector.main(argv) == 0
    # the 120x160 file's weights loaded into the 192x256 network (checked against onnxruntime
    # at the file's own size), and the export is a 192x256 detector with its own anchors
    assert onnx_input_hw(base) == (120, 160)
    assert onnx_input_hw(models / "detector.onnx") == (192, 256)
    # the shipped file is such a detector
    assert onnx_input_hw(MODELS / "detector.onnx") == (192, 256)
    meta = _check_onnx(models / "detector.onnx", "detector", ["cls_logits", "bbox_regression"],
                       input_hw=(192, 256))
    spec = json.loads(meta["dualdrive.anchors"])
    assert spec["feature_maps"] == [[48, 64], [24, 32], [12, 16], [6, 8], [3, 4]]
    assert json.loads((out / "metrics.json").read_text())["input_hw"] == [192, 256]
    _parity(models, "detector", ["cls_logits", "bbox_regression"], input_hw=(192, 256))
    # the fixture input is the test frame resized as brake-proc resizes it, not a new frame
    fixture = np.fromfile(models / "fixtures" / "detector.input.f32", "<f4")
    assert fixture.size == 192 * 256 and np.ptp(fixture) > 0.1
    # the evaluation reads the scaled file at its size (and its second look at that size)
    rc = eval_main(["--model", str(models / "detector.onnx"), "--data", str(tiny_dataset),
                    "--cache-dir", str(tmp_path / "cache"), "--thresholds", "0.5",
                    "--threads", "1", "--out", str(tmp_path / "eval.json")])
    assert rc == 0 and json.loads((tmp_path / "eval.json").read_text())["test_frames"] > 0
    for bad in ("0.2", "4", "x"):
        with pytest.raises(SystemExit):
            train_detector.main(["--data", str(tiny_dataset), "--out", str(out),
                                 "--input-scale", bad])
        err = capsys.readouterr().err
        assert "--input-scale" in err and bad in err


def test_oversample_condition_repeats_only_the_named_road(tiny_dataset, tmp_path, capsys):
    conds = np.array(["highway/day/rain", "city/day/sunny", "highway/night/clear",
                      "city/night/rain"])
    over = train_steering.oversample_conditions
    assert over(np.array([0, 1, 2, 3]), conds, []).tolist() == [0, 1, 2, 3]
    assert sorted(over(np.array([0, 1, 2, 3, 1]), conds, [("highway", 2)]).tolist()) == \
        [0, 0, 1, 1, 2, 2, 3]
    # the first matching prefix counts
    assert sorted(over(np.array([0, 1, 2, 3]), conds,
                       [("highway/day", 3), ("highway", 2)]).tolist()) == [0, 0, 0, 1, 2, 2, 3]
    common = ["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--epochs", "1",
              "--batch-size", "32", "--max-steps-per-epoch", "1", "--no-progress"]
    assert train_steering.main(common + ["--out", str(tmp_path / "hw"),
                                         "--oversample-condition", "highway=2"]) == 0
    assert "frames of highway* x2" in (tmp_path / "hw" / "train.log").read_text()
    # a prefix no frame has is named with the conditions found, not silently ignored
    assert train_steering.main(common + ["--out", str(tmp_path / "typo"),
                                         "--oversample-condition", "motorway=2"]) == 2
    err = capsys.readouterr().err
    assert "motorway" in err and "highway/day/sunny" in err
    for bad in ("highway", "highway=0", "=2", "highway=two"):
        with pytest.raises(SystemExit):
            train_steering.main(common + ["--out", str(tmp_path / "bad"),
                                          "--oversample-condition", bad])
        assert "expected PREFIX=N" in capsys.readouterr().err


def test_the_stem_ablation_starts_from_a_paper_network_checkpoint(tiny_dataset, tmp_path):
    common = ["--data", str(tiny_dataset), "--epochs", "1", "--batch-size", "32",
              "--max-steps-per-epoch", "1", "--no-progress"]
    paper = tmp_path / "paper"
    assert train_steering.main(common + ["--model", "pilotnet_modified", "--out", str(paper)]) == 0
    wide = tmp_path / "wide"
    assert train_steering.main(common + ["--model", "pilotnet_modified_stem4", "--out", str(wide),
                                         "--init", str(paper / "best.pt"), "--lr", "0"]) == 0
    assert "widened from pilotnet_modified's weights" in (wide / "train.log").read_text()
    m_paper = json.loads((paper / "metrics.json").read_text())
    m_wide = json.loads((wide / "metrics.json").read_text())
    assert m_wide["parameters"] == 303_327
    # lr 0: the widened network is the paper network's function, so it scores the same
    assert m_wide["test"]["mse"] == pytest.approx(m_paper["test"]["mse"], rel=1e-4)
