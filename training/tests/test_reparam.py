"""--train-batchnorm: BN while training, folded into the convolutions (reparam.py)."""
import json

import numpy as np
import onnx
import pytest
import torch

from dualdrive_training import train_steering
from dualdrive_training.export import onnxruntime_outputs
from dualdrive_training.models import (PAPER_PARAMS, PilotNetModified, build_steering_model,
                                       count_parameters)
from dualdrive_training.reparam import BatchNormTrainer

from test_train_export import _check_onnx, _parity


def _inputs(n, seed):
    g = torch.Generator().manual_seed(seed)
    # road-like inputs: a per-image brightness offset and contrast, so the BN stats are not (0, 1)
    base = torch.randn(n, 1, 120, 160, generator=g)
    return base * (0.5 + torch.rand(n, 1, 1, 1, generator=g)) + torch.randn(n, 1, 1, 1,
                                                                             generator=g)


def _trained_bn_model(name, steps=4, seed=0):
    torch.manual_seed(seed)
    m = BatchNormTrainer(build_steering_model(name))
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    m.train()
    for s in range(steps):
        x = _inputs(8, 100 + s)
        y = torch.linspace(-0.5, 0.5, 8).view(-1, 1)
        loss = torch.nn.functional.mse_loss(m(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return m


@pytest.mark.parametrize("name", ["pilotnet_modified", "pilotnet"])
def test_fold_computes_the_bn_networks_eval_function(name):
    m = _trained_bn_model(name)
    # the BN statistics and affine parameters moved away from their defaults
    bn = m.bn["0"]
    assert bn.running_mean.abs().max() > 1e-3 and (bn.running_var - 1).abs().max() > 1e-3
    assert (bn.weight - 1).abs().max() > 1e-4 and bn.bias.abs().max() > 1e-4
    x = _inputs(6, 7)
    with torch.no_grad():
        ref = m.eval()(x)
        folded = m.fold()
        out = folded(x)
    assert ref.std() > 1e-3  # not a constant (dead) network
    assert torch.allclose(out, ref, atol=1e-5, rtol=0)
    # channels-last (as in training) gives the same fold
    cl = m.to(memory_format=torch.channels_last).fold()
    with torch.no_grad():
        assert torch.allclose(cl(x.contiguous(memory_format=torch.channels_last)), ref,
                              atol=1e-5, rtol=0)
    # the BN network's train mode differs (batch statistics): the test above is not trivial
    with torch.no_grad():
        assert (m.train()(x) - ref).abs().max() > 1e-4


def test_folded_network_is_the_papers_architecture():
    m = _trained_bn_model("pilotnet_modified", steps=1)
    plain = build_steering_model("pilotnet_modified")
    folded = m.fold()
    assert type(folded) is PilotNetModified
    assert count_parameters(folded) == 303_180 == PAPER_PARAMS["pilotnet_modified"]
    assert count_parameters(m) > count_parameters(folded)  # the BNs only exist while training
    fs, ps = folded.state_dict(), plain.state_dict()
    assert list(fs) == list(ps)
    assert all(fs[k].shape == ps[k].shape for k in ps)
    assert not any(isinstance(q, torch.nn.BatchNorm2d) for q in folded.modules())
    # a BN after every conv layer feeding a ReLU: 5 separable (after the pointwise) + 2 1x1
    assert len(m.bn) == 7
    for key, bn in m.bn.items():
        layer = m.net.features[int(key)]
        assert isinstance(m.net.features[int(key) + 1], torch.nn.ReLU)
        conv = layer[-1] if isinstance(layer, torch.nn.Sequential) else layer
        assert conv.kernel_size == (1, 1) and conv.bias is not None
        assert bn.num_features == conv.out_channels
    # the fold does not touch the training network
    before = {k: v.clone() for k, v in m.state_dict().items()}
    m.fold()
    assert all(torch.equal(before[k], v) for k, v in m.state_dict().items())


def test_calibration_from_plain_weights_keeps_the_function():
    torch.manual_seed(1)
    plain = build_steering_model("pilotnet_modified").eval()
    m = BatchNormTrainer(plain)
    x = _inputs(16, 3)
    assert m.calibrate([x]) == 16
    with torch.no_grad():
        ref = plain(x)
        # float32 rounding, amplified by the random (He-initialised) network's large activations
        scale = 5 * float(ref.abs().max())
        # train mode on the calibration batch: batch statistics == calibrated ones
        assert (m.train()(x) - ref).abs().max() <= 1e-4 * scale
        # eval mode: every BN is the identity, on any input
        assert (m.eval()(x) - ref).abs().max() <= 1e-4 * scale
        y = _inputs(4, 4)
        assert (m.eval()(y) - plain(y)).abs().max() <= 5e-4 * float(plain(y).abs().max())
        assert (m.fold()(y) - plain(y)).abs().max() <= 5e-4 * float(plain(y).abs().max())
    # the statistics are those of the pointwise conv's output (mean per channel)
    h = plain.features[0](x)
    assert torch.allclose(m.bn["0"].running_mean, h.mean(dim=(0, 2, 3)), atol=1e-4)
    assert torch.allclose(m.bn["0"].bias, h.mean(dim=(0, 2, 3)), atol=1e-4)
    var = h.var(dim=(0, 2, 3), unbiased=False)
    assert torch.allclose(m.bn["0"].weight, torch.sqrt(var + 1e-5), rtol=1e-4)
    # without calibration (gamma 1, beta 0) the BN network trains as another function
    with torch.no_grad():
        assert (BatchNormTrainer(plain).train()(x) - ref).abs().max() > 0.01 * scale


def test_recomputed_statistics_are_the_batch_averages():
    m = _trained_bn_model("pilotnet_modified", steps=1)
    xs = [_inputs(8, 10), _inputs(8, 11)]
    assert m.recompute_statistics(xs) == 16
    assert m.bn["0"].momentum == 0.1 and m.training
    with torch.no_grad():
        h = [m.net.features[0](x) for x in xs]
    mean = torch.stack([t.mean(dim=(0, 2, 3)) for t in h]).mean(0)
    assert torch.allclose(m.bn["0"].running_mean, mean, atol=1e-5)


def test_train_batchnorm_end_to_end_export_parity_and_resume(tiny_dataset, tmp_path, capsys):
    init_run = tmp_path / "plain"
    common = ["--data", str(tiny_dataset), "--model", "pilotnet_modified", "--batch-size", "32",
              "--max-steps-per-epoch", "2", "--no-progress", "--threads", "1"]
    assert train_steering.main(common + ["--out", str(init_run), "--epochs", "1"]) == 0
    out, models = tmp_path / "bn", tmp_path / "models"
    argv = common + ["--out", str(out), "--epochs", "2", "--train-batchnorm", "--init",
                     str(init_run / "best.pt"), "--ema-decay", "0.9", "--teacher",
                     str(init_run / "best.pt"), "--export-dir", str(models)]
    assert train_steering.main(argv) == 0
    text = (out / "train.log").read_text()
    assert "BNs calibrated on 160 training samples" in text
    m = json.loads((out / "metrics.json").read_text())
    assert m["parameters"] == 303_180 and np.isfinite(m["test"]["mse"])
    # best.pt is the plain (folded) network
    best = torch.load(out / "best.pt", map_location="cpu")
    plain = build_steering_model("pilotnet_modified")
    assert list(best["model"]) == list(plain.state_dict())
    plain.load_state_dict(best["model"])
    # last.pt keeps the BN network (and the BN average) for --resume
    last = torch.load(out / "last.pt", map_location="cpu")
    assert last["train_batchnorm"] is True
    assert any(k.startswith("bn.") for k in last["model"]) and any(
        k.startswith("bn.") for k in last["ema"])
    # the export is the paper's architecture: no BatchNormalization node, 303,180 weights
    _check_onnx(models / "pilotnet_modified.onnx", "pilotnet_modified", ["steering"])
    proto = onnx.load(str(models / "pilotnet_modified.onnx"))
    assert "BatchNormalization" not in {n.op_type for n in proto.graph.node}
    assert sum(int(np.prod(t.dims)) for t in proto.graph.initializer) == 303_180
    _parity(models, "pilotnet_modified", ["steering"])
    x = torch.from_numpy(np.fromfile(models / "fixtures" / "pilotnet_modified.input.f32", "<f4")
                         .reshape(1, 1, 120, 160))
    got = onnxruntime_outputs(models / "pilotnet_modified.onnx", x)
    if got is not None:  # the export is best.pt's network
        with torch.no_grad():
            assert abs(float(plain.eval()(x)) - float(got[0].ravel()[0])) < 1e-5
    # the best.pt of a BN run is a valid --init / --teacher for a plain run
    assert train_steering.main(common + ["--out", str(tmp_path / "again"), "--epochs", "1",
                                         "--init", str(out / "best.pt")]) == 0
    # resume goes on with the BN network; resuming without the flag is a clear error
    assert train_steering.main(argv[:argv.index("--epochs") + 1] + ["3"] +
                               argv[argv.index("--epochs") + 2:] + ["--resume"]) == 0
    assert len((out / "log.csv").read_text().splitlines()) == 4
    assert "resumed from" in (out / "train.log").read_text()
    capsys.readouterr()
    rc = train_steering.main(common + ["--out", str(out), "--epochs", "4", "--resume"])
    assert rc == 2
    assert "--train-batchnorm" in capsys.readouterr().err


def test_train_batchnorm_from_scratch_runs(tiny_dataset, tmp_path):
    out = tmp_path / "scratch"
    argv = ["--data", str(tiny_dataset), "--model", "pilotnet", "--out", str(out), "--epochs",
            "1", "--batch-size", "32", "--max-steps-per-epoch", "2", "--no-progress",
            "--threads", "1", "--train-batchnorm"]
    assert train_steering.main(argv) == 0
    assert "BNs calibrated" not in (out / "train.log").read_text()
    best = torch.load(out / "best.pt", map_location="cpu")
    assert list(best["model"]) == list(build_steering_model("pilotnet").state_dict())
