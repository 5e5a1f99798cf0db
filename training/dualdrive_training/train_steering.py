"""dualdrive-train-steering: train PilotNet or the modified PilotNet on a dualdrive dataset.

Recipe (the paper's, with a better schedule): split by drive (test 15/80 of the frames,
stratified by condition; a validation share of the training drives drives early stopping),
batch 300, Adam, MSE, per-sample augmentation with p=0.5 (zoom, flip with negated angle,
brightness), warm-up + cosine learning rate, channels-last on CPU. Writes to --out:
last.pt / best.pt (checkpoints), log.csv (one row per epoch), curves.png, metrics.json.
"""
from __future__ import annotations

import argparse
import copy
import json
import logging
import sys
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from . import data as D
from .errors import CheckpointError, DualdriveError
from .hints import DenseHint, capture_output, first_dense
from .models import (ABLATION_OF, STEERING_MODELS, build_steering_model, count_parameters,
                     widen_from)
from .expand import MAX_POINTWISE_POSITIONS, ExpansionError, LinearExpansion
from .reparam import BatchNormTrainer
from .revive import ReviveError, copy_touched, reset_optimizer_state, revive_dead_units
from .trainutil import (CsvLog, Schedule, Timer, batches, checkpoint_epoch, load_checkpoint,
                        plot_curves, resume_checkpoint, run_cli, set_lr, start_run)

log = logging.getLogger("dualdrive.train_steering")
#: Frames the hint adapter is least-squares fitted on before training (--hint-weight).
HINT_FIT_FRAMES = 3000

FIELDS = ["epoch", "train_loss", "val_mse", "val_mae", "lr", "epoch_s", "elapsed_s", "samples"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dualdrive-train-steering",
        description=__doc__.split("\n\n")[0] + " Recipe and outputs: see training/README.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", required=True, type=Path,
                   help="dataset directory (labels.csv + frames/, docs/interfaces.md); "
                        "balanced/mirrored with `sim balance` / `sim mirror` or not")
    p.add_argument("--extra-train", type=Path, action="append", default=[], metavar="DIR",
                   help="another dataset whose frames only join the training set (repeatable), "
                        "e.g. on-policy recordings (`eval --record`, DAgger); the validation and "
                        "test splits stay --data's held-out drives")
    p.add_argument("--model", required=True, choices=sorted(STEERING_MODELS))
    p.add_argument("--target", default="auto", choices=["auto", "steering", "expert_steering"],
                   help="label column; auto = expert_steering when labels.csv has it (the clean "
                        "expert command, better when the data was collected with noise "
                        "injection), else steering")
    p.add_argument("--out", type=Path, default=None, help="run directory (default runs/<model>)")
    p.add_argument("--epochs", type=int, default=30, help="maximum number of epochs")
    p.add_argument("--time-budget-min", type=float, default=None,
                   help="wall-clock budget: the LR schedule anneals by then and training stops")
    p.add_argument("--batch-size", type=int, default=300)
    p.add_argument("--lr", type=float, default=2e-3, help="peak learning rate (Adam)")
    p.add_argument("--weight-decay", type=float, default=0.0)
    p.add_argument("--aug-prob", type=float, default=0.5, help="per-sample augmentation chance")
    p.add_argument("--patience", type=int, default=8,
                   help="early stopping: epochs without validation improvement")
    p.add_argument("--select-by", default="val_mse", choices=["val_mse", "val_mae"],
                   help="validation metric for best.pt and early stopping; val_mae is robust to "
                        "the few sharp-turn frames that can dominate the validation MSE (one "
                        "percent of the frames carried 73%% of it for sim-v3-bm)")
    p.add_argument("--test-fraction", type=float, default=15 / 80)
    p.add_argument("--val-fraction", type=float, default=0.1,
                   help="share of the training drives held out for early stopping")
    p.add_argument("--max-frames", type=int, default=None,
                   help="use at most this many frames (whole drives, all conditions)")
    p.add_argument("--max-steps-per-epoch", type=int, default=None,
                   help="cap the steps per epoch (smoke tests, or more validation points and "
                        "best.pt candidates on a large training set: each epoch is a fresh "
                        "random subset)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue from <out>/last.pt")
    p.add_argument("--oversample-turns", type=int, default=1,
                   help="repeat each training frame whose |label| >= --turn-threshold this many "
                        "times per epoch (sharp turns are rare but decide closed-loop autonomy)")
    p.add_argument("--turn-threshold", type=float, default=0.25)
    p.add_argument("--oversample-condition", type=_condition_repeat, action="append", default=[],
                   metavar="PREFIX=N",
                   help="repeat each training frame whose condition (road/time/weather) starts "
                        "with PREFIX N times per epoch, after --oversample-turns (repeatable; "
                        "e.g. highway=2: the road where the modified model lags)")
    p.add_argument("--init", type=Path, default=None,
                   help="start from the weights of this checkpoint of the same model (a previous "
                        "run's best.pt, or a shipped .onnx such as models/pilotnet_modified.onnx) "
                        "to fine-tune on new data; optimizer, schedule and epochs start afresh")
    p.add_argument("--teacher", type=Path, default=None, metavar="MODEL",
                   help="distil from this trained steering model (.onnx with dualdrive metadata, "
                        "or a best.pt): the loss adds the MSE to the teacher's output on the same "
                        "augmented input, weighted by --distill-weight")
    p.add_argument("--distill-weight", type=float, default=0.5,
                   help="with --teacher: loss = (1 - w) * MSE(label) + w * MSE(teacher)")
    p.add_argument("--teacher-flip-average", action="store_true",
                   help="with --teacher: the soft label is the teacher's mean of its answer on the "
                        "frame and the negated answer on the mirrored frame - a mirror-symmetric "
                        "teacher, on our test drives 12%% lower MSE than the plain one (session 24); "
                        "costs a second teacher pass per step")
    p.add_argument("--hint-weight", type=float, default=0.0,
                   help="with --teacher: also add this weight x the hint loss - how far a linear "
                        "map of the student's first dense layer (pre-activations) is from the "
                        "teacher's, relative to the teacher's mean square (1.0 = carries nothing "
                        "of it); the map is trained with the student and not exported (0 = off)")
    p.add_argument("--hint-until", type=float, default=None,
                   help="with --hint-weight: the hint's weight falls linearly from --hint-weight at "
                        "the start to 0 at this fraction of the schedule (0-1], and stays 0 after: "
                        "the hint shapes the trunk early, the annealing tunes the steering alone "
                        "(default: the same weight throughout)")
    p.add_argument("--ema-decay", type=float, default=0.0,
                   help="keep an exponential moving average of the weights with this decay per "
                        "step (e.g. 0.999; 0 = off); validation, best.pt and the export use it")
    p.add_argument("--revive-dead", action="store_true",
                   help="before training, give every ReLU unit that never fires on a sample of "
                        "training frames new incoming weights (firing on half the sample) and "
                        "zero outgoing weights: the same function, but the unit learns again "
                        "(dead units get no gradient; revive.py)")
    p.add_argument("--revive-every", type=int, default=0,
                   help="with --revive-dead: revive again every this many steps (0 = only at "
                        "the start); Adam's moments for the changed weights are reset and the "
                        "weight average takes the change")
    p.add_argument("--revive-threshold", type=float, default=0.0,
                   help="with --revive-dead: a unit counts as dead when it fires on at most this "
                        "share of the sample's values (default 0: never)")
    p.add_argument("--train-batchnorm", action="store_true",
                   help="train with a BatchNorm after every convolution that feeds a ReLU: BN "
                        "conditions the optimisation of the small network, whose architecture "
                        "has no BN. It is folded into the preceding convolution at every "
                        "checkpoint, so validation, best.pt and the export are the plain "
                        "architecture (same parameters, nothing changes at run time); last.pt "
                        "keeps the BN network for --resume. With --init, each BN starts from "
                        "the statistics of a few training batches (the same function). With "
                        "--ema-decay, the average's BN statistics are recomputed before each "
                        "validation")
    p.add_argument("--expand-dense", type=int, default=0, metavar="RATE",
                   help="train every dense layer as a product of two factors (rate x its outputs "
                        "wide, no nonlinearity between; ExpandNets): the same function class, "
                        "a better-conditioned optimisation for the small network. Multiplied "
                        "back at every checkpoint, so validation, best.pt and the export are the "
                        "plain architecture (same parameters); last.pt keeps the factors for "
                        "--resume. Starts from --init as the same function. 0: off")
    p.add_argument("--expand-pointwise", type=int, default=0, metavar="RATE",
                   help="with --expand-dense: also expand the 1x1 convolutions on maps of at "
                        f"most {MAX_POINTWISE_POSITIONS} positions (the larger maps would "
                        "multiply the training cost). 0: off")
    p.add_argument("--export-dir", type=Path, default=None,
                   help="after training, export <model>.onnx + fixtures into this directory "
                        "(e.g. models)")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="where the decoded uint8 frames are cached (default <out>/cache)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bars")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def load_steering_weights(model: torch.nn.Module, path: Path, model_name: str) -> None:
    """Weights of ``model_name`` from a best.pt / last.pt or a shipped .onnx file.

    An ablation (``ABLATION_OF``) also starts from its paper network's file: widened, same function.
    """
    paper_name = ABLATION_OF.get(model_name)
    if paper_name is not None and (path.suffix == ".onnx" or load_checkpoint(
            path, kind="steering").get("model_name") == paper_name):
        paper = build_steering_model(paper_name)
        load_steering_weights(paper, path, paper_name)
        widen_from(paper, model)
        log.info("--init: %s widened from %s's weights (the same function)", model_name,
                 paper_name)
        return
    if path.suffix == ".onnx":
        from .onnx_init import load_onnx_weights

        load_onnx_weights(model, path, input_shape=(1, 1, 120, 160))
    else:
        model.load_state_dict(load_checkpoint(path, kind="steering",
                                              model_name=model_name)["model"])


def hint_weight_at(weight: float, until: float | None, progress: float) -> float:
    """The hint's weight at this point of the schedule (``--hint-until``)."""
    if until is None:
        return weight
    return weight * max(0.0, 1.0 - progress / until)


def _hint(args, model: torch.nn.Module, teacher: torch.nn.Module | None,
          ds: D.SteeringDataset, tr_epoch: np.ndarray) -> DenseHint | None:
    """The hint adapter for --hint-weight, least-squares fitted on a few training batches."""
    if args.hint_weight == 0.0:
        if args.hint_until is not None:
            raise DualdriveError("--hint-until: needs --hint-weight")
        return None
    if teacher is None:
        raise DualdriveError("--hint-weight: needs --teacher (the units to match are the "
                             "teacher's)")
    if not args.hint_weight > 0.0:
        raise DualdriveError(f"--hint-weight: expected a value >= 0, found {args.hint_weight}")
    if args.train_batchnorm:
        raise DualdriveError("--hint-weight: not supported with --train-batchnorm")
    if args.hint_until is not None and not 0.0 < args.hint_until <= 1.0:
        raise DualdriveError(f"--hint-until: expected a fraction of the schedule in (0, 1], "
                             f"found {args.hint_until}")
    hint = DenseHint(model, teacher)
    gen = torch.Generator().manual_seed(args.seed * 1000 + 700)
    pick = torch.from_numpy(tr_epoch)[torch.randperm(len(tr_epoch), generator=gen)[:HINT_FIT_FRAMES]]
    s_units, t_units = [], []
    with torch.no_grad():
        for chunk in pick.split(args.batch_size):
            x = ((ds.images[chunk].float().div_(255.0) - D.STEERING_MEAN) / D.STEERING_STD
                 ).contiguous(memory_format=torch.channels_last)
            with capture_output(first_dense(model)) as su, \
                    capture_output(first_dense(teacher)) as tu:
                model(x)
                teacher(x)
            s_units.append(su.value)
            t_units.append(tu.value)
    left = hint.fit(torch.cat(s_units), torch.cat(t_units))
    log.info("--hint-weight %g: adapter fitted on %d frames, relative hint loss at the start "
             "%.4f", args.hint_weight, len(pick), left)
    return hint


def soft_label(teacher: torch.nn.Module, x: torch.Tensor, *, flip_average: bool) -> torch.Tensor:
    """The teacher's steering for a batch; with ``flip_average`` made mirror-symmetric:
    (t(x) - t(mirror(x))) / 2, which a mirrored frame answers with exactly the negated value."""
    soft = teacher(x).view(-1)
    if flip_average:
        soft = 0.5 * (soft - teacher(torch.flip(x, dims=[3])).view(-1))
    return soft


def load_teacher(path: Path) -> torch.nn.Module:
    """A frozen steering model for distillation; its architecture comes from the file."""
    if path.suffix == ".onnx":
        import onnx

        if not path.is_file():
            raise DualdriveError(f"{path}: --teacher file does not exist")
        meta = {p.key: p.value for p in onnx.load(str(path), load_external_data=False)
                .metadata_props}
        name = meta.get("dualdrive.model_name")
        if name not in STEERING_MODELS:
            raise DualdriveError(f"{path}: metadata field 'dualdrive.model_name' expected one of "
                                 f"{sorted(STEERING_MODELS)}, found {name!r}")
    else:
        ck = load_checkpoint(path, kind="steering")
        name = ck.get("model_name")
    teacher = build_steering_model(name)
    load_steering_weights(teacher, path, name)
    teacher = teacher.to(memory_format=torch.channels_last).eval()
    for q in teacher.parameters():
        q.requires_grad_(False)
    log.info("--teacher: %s (%s, %d parameters)", path, name, count_parameters(teacher))
    return teacher


class WeightAverage:
    """Exponential moving average of a model's weights (a copy that is evaluated and shipped)."""

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        import copy

        self.decay = decay
        self.model = copy.deepcopy(model)
        for q in self.model.parameters():
            q.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        for a, q in zip(self.model.parameters(), model.parameters()):
            a.mul_(self.decay).add_(q.detach(), alpha=1.0 - self.decay)
        for a, q in zip(self.model.buffers(), model.buffers()):
            a.copy_(q)


@torch.no_grad()
def predict(model: torch.nn.Module, images: torch.Tensor, idx: np.ndarray,
            batch: int = 1000) -> torch.Tensor:
    model.eval()
    out = []
    for s in range(0, len(idx), batch):
        x = D.to_input(images[idx[s:s + batch]]).contiguous(memory_format=torch.channels_last)
        out.append(model(x).view(-1))
    return torch.cat(out) if out else torch.zeros(0)


def metrics_by_condition(pred: torch.Tensor, y: torch.Tensor, conds: np.ndarray) -> dict:
    err = pred - y
    res = {"mse": float((err ** 2).mean()), "mae": float(err.abs().mean()), "n": int(len(y)),
           "per_condition": {}}
    for c in sorted(set(conds.tolist())):
        m = torch.from_numpy(conds == c)
        e = err[m]
        res["per_condition"][c] = {"mse": float((e ** 2).mean()), "mae": float(e.abs().mean()),
                                   "n": int(m.sum())}
    return res


def _condition_repeat(text: str) -> tuple[str, int]:
    prefix, sep, n = text.partition("=")
    try:
        repeat = int(n)
    except ValueError:
        repeat = 0
    if not sep or not prefix or repeat < 1:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected PREFIX=N with a condition prefix such as highway or "
            f"city/night and a whole number N >= 1")
    return prefix, repeat


def oversample_conditions(epoch_idx: np.ndarray, conditions: np.ndarray,
                          specs: list[tuple[str, int]]) -> np.ndarray:
    """``epoch_idx`` with every index whose condition starts with a spec's prefix repeated
    that spec's number of times (the first matching spec counts). A prefix that matches no
    training frame is an error: a typo must not silently train on the plain mix."""
    if not specs:
        return epoch_idx
    conds = conditions[epoch_idx]
    repeat = np.ones(len(epoch_idx), dtype=np.int64)
    done = np.zeros(len(epoch_idx), dtype=bool)
    for prefix, n in specs:
        hit = np.char.startswith(conds.astype(str), prefix) & ~done
        if not hit.any():
            raise DualdriveError(f"--oversample-condition {prefix}={n}: no training frame has a "
                                 f"condition starting with {prefix!r} (found: "
                                 f"{', '.join(sorted(set(conds.tolist())))})")
        repeat[hit] = n
        done |= hit
        log.info("oversampling %d frames of %s* x%d", int(hit.sum()), prefix, n)
    out = np.repeat(epoch_idx, repeat)
    log.info("--oversample-condition: %d -> %d samples per epoch", len(epoch_idx), len(out))
    return out


def oversample_turns(train_idx: np.ndarray, labels: torch.Tensor, repeat: int,
                     threshold: float) -> np.ndarray:
    """``train_idx`` with every index whose |label| >= ``threshold`` repeated ``repeat`` times."""
    if repeat <= 1:
        return train_idx
    sharp = np.abs(labels.numpy()[train_idx]) >= threshold
    extra = np.repeat(train_idx[sharp], repeat - 1)
    log.info("oversampling %d sharp-turn frames (|label| >= %.2f) x%d: %d -> %d per epoch",
             int(sharp.sum()), threshold, repeat, len(train_idx), len(train_idx) + len(extra))
    return np.concatenate([train_idx, extra])


#: Training batches for the BN calibration from --init and the EMA's BN statistics.
BN_STAT_BATCHES = 5
#: training batches (un-augmented) a --revive-dead pass measures the units on
REVIVE_SAMPLE_BATCHES = 10


def _train_inputs(ds, tr_epoch: np.ndarray, n_batches: int, args,
                  gen: torch.Generator, *, augment: bool = True):
    """``n_batches`` random training batches as network inputs, augmented as in training
    unless ``augment`` is False."""
    for _ in range(n_batches):
        idx = torch.from_numpy(tr_epoch)[torch.randint(len(tr_epoch), (args.batch_size,),
                                                       generator=gen)]
        x01 = ds.images[idx].float().div_(255.0)
        if augment:
            x01, _ = D.augment_steering(x01, ds.steering[idx], p=args.aug_prob, generator=gen)
        yield ((x01 - D.STEERING_MEAN) / D.STEERING_STD).contiguous(
            memory_format=torch.channels_last)


def _batchnorm_model(plain: torch.nn.Module, args, ds, tr_epoch: np.ndarray) -> BatchNormTrainer:
    """The --train-batchnorm training network around ``plain``; from --init weights its BNs are
    calibrated on a few training batches so that it starts as the same function."""
    try:
        model = BatchNormTrainer(plain).to(memory_format=torch.channels_last)
    except ValueError as e:
        raise DualdriveError(f"--train-batchnorm: not supported for --model {args.model} "
                             f"({e})") from None
    log.info("--train-batchnorm: %d BatchNorm2d layers while training (%d parameters), folded "
             "into the convolutions at every checkpoint (%d parameters)", len(model.bn),
             count_parameters(model), count_parameters(plain))
    if args.init is not None and not args.resume:
        gen = torch.Generator().manual_seed(args.seed * 1000 + 999)
        xs = list(_train_inputs(ds, tr_epoch, BN_STAT_BATCHES, args, gen))
        n = model.calibrate(xs)
        with torch.no_grad():
            ref = plain.eval()(xs[0]).view(-1)
            probe = copy.deepcopy(model)
            d_eval = float((probe.eval()(xs[0]).view(-1) - ref).abs().max())
            d_train = float((probe.train()(xs[0]).view(-1) - ref).abs().max())
            d_fold = float((model.fold()(xs[0]).view(-1) - ref).abs().max())
        log.info("--train-batchnorm: BNs calibrated on %d training samples; max |output - "
                 "plain| on a batch: eval %.2e, train mode %.2e, folded %.2e (label std %.3f)",
                 n, d_eval, d_train, d_fold, float(ds.steering[tr_epoch].std()))
    return model


def _expanded_model(plain: torch.nn.Module, args) -> LinearExpansion:
    """The --expand-dense training network around ``plain`` (the same function)."""
    try:
        model = LinearExpansion(plain, args.expand_dense, args.expand_pointwise,
                                seed=args.seed * 1000 + 888)
    except ExpansionError as e:
        raise DualdriveError(f"--expand-dense / --expand-pointwise: {e}") from None
    model = model.to(memory_format=torch.channels_last)
    log.info("--expand-dense %d --expand-pointwise %d: %s trained as factor pairs (%d "
             "parameters while training), multiplied back at every checkpoint (%d parameters)",
             args.expand_dense, args.expand_pointwise, ", ".join(model.expanded),
             count_parameters(model), count_parameters(plain))
    return model


def _expanding(args) -> bool:
    if args.expand_pointwise and not args.expand_dense:
        raise DualdriveError("--expand-pointwise: needs --expand-dense")
    if args.expand_dense < 0 or args.expand_pointwise < 0:
        raise DualdriveError(f"--expand-dense / --expand-pointwise: expected rates >= 0, found "
                             f"{args.expand_dense} / {args.expand_pointwise}")
    if args.expand_dense:
        for flag, on in (("--train-batchnorm", args.train_batchnorm),
                         ("--revive-dead", args.revive_dead), ("--hint-weight", args.hint_weight)):
            if on:
                raise DualdriveError(f"--expand-dense: not supported with {flag}")
    return args.expand_dense > 0


def _revive(args, model: torch.nn.Module, ds, tr_epoch: np.ndarray, step: int):
    """One --revive-dead pass on REVIVE_SAMPLE_BATCHES un-augmented training batches."""
    gen = torch.Generator().manual_seed(args.seed * 1000 + 777 + step)
    batches = list(_train_inputs(ds, tr_epoch, REVIVE_SAMPLE_BATCHES, args, gen, augment=False))
    try:
        report = revive_dead_units(model, batches, threshold=args.revive_threshold,
                                   generator=gen)
    except ReviveError as e:
        raise DualdriveError(f"--revive-dead: {e}") from None
    log.info("--revive-dead at step %d: revived %d units (%s)", step, report.revived,
             report.summary())
    return report


def _check_revive_args(args) -> None:
    if not args.revive_dead:
        if args.revive_every or args.revive_threshold:
            raise DualdriveError("--revive-every / --revive-threshold: need --revive-dead")
        return
    if args.train_batchnorm:
        raise DualdriveError("--revive-dead: not supported with --train-batchnorm (a BN would "
                             "rescale the silenced units)")
    if args.revive_every < 0:
        raise DualdriveError(f"--revive-every: expected steps >= 0, found {args.revive_every}")
    if not 0.0 <= args.revive_threshold < 0.5:
        raise DualdriveError(f"--revive-threshold: expected a share in [0, 0.5), found "
                             f"{args.revive_threshold}")


def _check_resume_flags(path: Path, args) -> None:
    ck = load_checkpoint(path, kind="steering", model_name=args.model)
    had = bool(ck.get("train_batchnorm", False))
    if had != bool(args.train_batchnorm):
        raise CheckpointError(
            f"{path}: the run was trained {'with' if had else 'without'} --train-batchnorm; "
            f"resume it {'with' if had else 'without'} the flag")
    had_expand = list(ck.get("expand", [0, 0]))
    if had_expand != [args.expand_dense, args.expand_pointwise]:
        raise CheckpointError(
            f"{path}: the run was trained with --expand-dense {had_expand[0]} --expand-pointwise "
            f"{had_expand[1]}; resume it with the same rates")
    had_hint = "hint_adapter" in ck
    if had_hint != (args.hint_weight != 0.0):
        raise CheckpointError(
            f"{path}: the run was trained {'with' if had_hint else 'without'} --hint-weight; "
            f"resume it {'with' if had_hint else 'without'} the flag")


def train(args: argparse.Namespace) -> dict:
    out: Path = args.out or Path("runs") / args.model
    start_run(args, out, log)
    target = args.target
    if target == "auto":
        header = (args.data / "labels.csv").open().readline() if (
            args.data / "labels.csv").is_file() else ""
        target = "expert_steering" if "expert_steering" in header.strip().split(",") else "steering"
    log.info("label column: %s", target)
    ds = D.load_dataset(args.data, cache_dir=args.cache_dir or out / "cache",
                        max_frames=args.max_frames, show_progress=not args.no_progress,
                        target=target)
    tr, va, te = D.split_by_drive(ds.drives, ds.conditions, test_fraction=args.test_fraction,
                                  val_fraction=args.val_fraction, seed=args.seed, ticks=ds.ticks)
    if args.extra_train:
        extras = [D.load_dataset(p, cache_dir=args.cache_dir or out / "cache",
                                 show_progress=not args.no_progress, target=target)
                  for p in args.extra_train]
        ds, extra_idx = D.with_training_only(ds, extras)
        del extras  # the parts' frames now live in ds.images; keep one copy, not two
        tr = np.concatenate([tr, extra_idx])
        log.info("--extra-train: %d frames from %s join the training set", len(extra_idx),
                 ", ".join(str(p) for p in args.extra_train))
    log.info("%d frames, %d drives: train %d, val %d, test %d frames", len(ds),
             len(set(ds.drives.tolist())), len(tr), len(va), len(te))
    if len(tr) == 0:
        raise DualdriveError(f"{args.data}: no training frames after the split by drive")
    if len(va) == 0:
        log.warning("no validation drives (too few drives): early stopping uses the training loss")

    tr_epoch = oversample_turns(tr, ds.steering, args.oversample_turns, args.turn_threshold)
    tr_epoch = oversample_conditions(tr_epoch, ds.conditions, args.oversample_condition)
    model = build_steering_model(args.model).to(memory_format=torch.channels_last)
    log.info("%s: %d parameters", args.model, count_parameters(model))
    if args.init is not None and not args.resume:
        load_steering_weights(model, args.init, args.model)
        log.info("--init: weights from %s", args.init)
    _check_revive_args(args)
    expanding = _expanding(args)
    if args.revive_dead and not args.resume:
        _revive(args, model, ds, tr_epoch, 0)
    if args.train_batchnorm:
        model = _batchnorm_model(model, args, ds, tr_epoch)
    if expanding:
        model = _expanded_model(model, args)
    teacher = load_teacher(args.teacher) if args.teacher is not None else None
    if teacher is not None and not 0.0 <= args.distill_weight <= 1.0:
        raise DualdriveError(f"--distill-weight: expected a value in [0, 1], found "
                             f"{args.distill_weight}")
    if args.teacher_flip_average and teacher is None:
        raise DualdriveError("--teacher-flip-average: needs --teacher")
    if args.teacher_flip_average and args.hint_weight:
        raise DualdriveError("--teacher-flip-average: not with --hint-weight (the hint reads the "
                             "teacher's pass on the frame as it is)")
    hint = _hint(args, model, teacher, ds, tr_epoch)
    opt = torch.optim.Adam(list(model.parameters())
                           + (list(hint.parameters()) if hint is not None else []),
                           lr=args.lr, weight_decay=args.weight_decay)
    steps_per_epoch, sched = Schedule.for_run(args, len(tr_epoch))
    start_epoch, step, best, bad, elapsed0 = 1, 0, float("inf"), 0, 0.0
    if not 0.0 <= args.ema_decay < 1.0:
        raise DualdriveError(f"--ema-decay: expected a value in [0, 1), found {args.ema_decay}")
    ema = WeightAverage(model, args.ema_decay) if args.ema_decay > 0 else None
    if args.resume:
        _check_resume_flags(out / "last.pt", args)
        ck, start_epoch, step, best, bad, elapsed0 = resume_checkpoint(
            out / "last.pt", model, opt, kind="steering", model_name=args.model)
        torch.set_rng_state(ck["torch_rng"])
        if ema is not None and "ema" in ck:
            ema.model.load_state_dict(ck["ema"])
        if hint is not None:
            hint.load_state_dict(ck["hint_adapter"])
        log.info("resumed from %s at epoch %d (best val mse %.5f)", out / "last.pt",
                 start_epoch, best)
    csvlog = CsvLog(out / "log.csv", FIELDS, resume=args.resume)
    timer = Timer(elapsed0)
    gen = torch.Generator().manual_seed(args.seed * 1000 + start_epoch)
    y_all = ds.steering
    stopped = "max epochs"
    for epoch in range(start_epoch, args.epochs + 1):
        if sched.done(step, timer.elapsed()):
            stopped = "time budget / schedule done"
            break
        model.train()
        t_ep = Timer()
        perm = torch.from_numpy(tr_epoch)[torch.randperm(len(tr_epoch), generator=gen)]
        it = batches(steps_per_epoch, f"{args.model} epoch {epoch}",
                     no_progress=args.no_progress)
        tot, n, hint_tot = 0.0, 0, 0.0
        for b in it:
            idx = perm[b * args.batch_size:(b + 1) * args.batch_size]
            x01 = ds.images[idx].float().div_(255.0)
            x01, y = D.augment_steering(x01, y_all[idx], p=args.aug_prob, generator=gen)
            x = ((x01 - D.STEERING_MEAN) / D.STEERING_STD).contiguous(
                memory_format=torch.channels_last)
            progress = sched.progress(step, timer.elapsed())
            lr = sched.lr(progress)
            set_lr(opt, lr)
            opt.zero_grad(set_to_none=True)
            with capture_output(first_dense(model)) if hint is not None else nullcontext() as su:
                pred = model(x).view(-1)
            loss = F.mse_loss(pred, y)
            if teacher is not None:
                with torch.no_grad(), (capture_output(first_dense(teacher))
                                       if hint is not None else nullcontext()) as tu:
                    soft = soft_label(teacher, x, flip_average=args.teacher_flip_average)
                w = args.distill_weight
                loss = (1.0 - w) * loss + w * F.mse_loss(pred, soft)
                if hint is not None:
                    hint_loss = hint.loss(su.value, tu.value)
                    hint_tot += float(hint_loss) * len(idx)
                    loss = loss + hint_weight_at(args.hint_weight, args.hint_until,
                                                 progress) * hint_loss
            loss.backward()
            opt.step()
            if ema is not None:
                ema.update(model)
            step += 1
            if args.revive_dead and args.revive_every and step % args.revive_every == 0:
                report = _revive(args, model, ds, tr_epoch, step)
                reset_optimizer_state(opt, report)
                if ema is not None:
                    copy_touched(ema.model, model, report)
                model.train()
            tot += float(loss) * len(idx)
            n += len(idx)
            if hasattr(it, "set_postfix"):
                it.set_postfix(loss=f"{tot / n:.4f}", lr=f"{lr:.2e}")
            if sched.done(step, timer.elapsed()):
                break
        train_loss = tot / max(1, n)
        scored = ema.model if ema is not None else model
        if args.train_batchnorm:
            if ema is not None:
                # the average's weights are not the live ones its running statistics follow
                scored.recompute_statistics(_train_inputs(
                    ds, tr_epoch, BN_STAT_BATCHES, args,
                    torch.Generator().manual_seed(args.seed * 1000 + 500 + epoch)))
            scored = scored.fold().to(memory_format=torch.channels_last)
        elif expanding:
            scored = scored.fold().to(memory_format=torch.channels_last)
        if len(va):
            pv = predict(scored, ds.images, va)
            val_mse = float(((pv - y_all[va]) ** 2).mean())
            val_mae = float((pv - y_all[va]).abs().mean())
        else:
            val_mse, val_mae = train_loss, float("nan")
        row = {"epoch": epoch, "train_loss": train_loss, "val_mse": val_mse, "val_mae": val_mae,
               "lr": lr, "epoch_s": t_ep.elapsed(), "elapsed_s": timer.elapsed(), "samples": n}
        csvlog.append(row)
        log.info("epoch %d: train %.5f val mse %.5f mae %.4f lr %.2e (%.0f s)%s", epoch,
                 train_loss, val_mse, val_mae, lr, row["epoch_s"],
                 f" hint {hint_tot / max(1, n):.4f}" if hint is not None else "")
        score = val_mae if args.select_by == "val_mae" and len(va) else val_mse
        best, bad = checkpoint_epoch(out, score, best, bad, kind="steering",
                                     model_name=args.model, model=model, opt=opt, epoch=epoch,
                                     step=step, timer=timer, args=args,
                                     best_extra={"val_mse": val_mse, "val_mae": val_mae,
                                                 "selected_by": args.select_by},
                                     last_extra={"torch_rng": torch.get_rng_state(),
                                                 "train_batchnorm": args.train_batchnorm,
                                                 "expand": [args.expand_dense,
                                                            args.expand_pointwise],
                                                 **({"hint_adapter": hint.state_dict()}
                                                    if hint is not None else {}),
                                                 **({"ema": ema.model.state_dict()}
                                                    if ema is not None else {})},
                                     scored_model=scored)
        plot_curves(csvlog.read(), out / "curves.png", f"{args.model}: MSE",
                    [("train_loss", "train (augmented)"), ("val_mse", "validation")])
        if bad >= args.patience:
            stopped = f"early stopping (no improvement for {bad} epochs)"
            break
    log.info("training stopped: %s", stopped)

    best_path = out / "best.pt"
    if args.train_batchnorm or expanding:  # best.pt is the folded (plain) network
        model = (ema.model if ema is not None else model).fold()
    if best_path.is_file():
        model.load_state_dict(load_checkpoint(best_path, kind="steering",
                                              model_name=args.model)["model"])
    pt = predict(model, ds.images, te) if len(te) else torch.zeros(0)
    test = metrics_by_condition(pt, y_all[te], ds.conditions[te]) if len(te) else {}
    if test:
        # what a constant (the training mean) scores: the floor any model must beat
        const = torch.full_like(y_all[te], float(y_all[tr].mean()))
        base = metrics_by_condition(const, y_all[te], ds.conditions[te])
        test["constant_baseline"] = {"mse": base["mse"], "mae": base["mae"]}
        test["label_column"] = target
    rows = csvlog.read()
    result = {
        "model": args.model, "parameters": count_parameters(model),
        "dataset": str(args.data), "dataset_sha256": ds.labels_sha256,
        "dataset_content_sha256": ds.content_sha256, "target": target,
        "extra_train": [str(p) for p in args.extra_train],
        "frames": {"train": len(tr), "val": len(va), "test": len(te)},
        "drives": {"train": len(set(ds.drives[tr].tolist())),
                   "val": len(set(ds.drives[va].tolist())),
                   "test": len(set(ds.drives[te].tolist()))},
        "epochs_run": len(rows), "stopped": stopped,
        "train_time_s": timer.elapsed(),
        "mean_epoch_s": float(np.mean([float(r["epoch_s"]) for r in rows])) if rows else None,
        "best_val_mse": best, "test": test,
        "torch": torch.__version__, "threads": torch.get_num_threads(),
    }
    (out / "metrics.json").write_text(json.dumps(result, indent=2, allow_nan=True) + "\n")
    if test:
        log.info("test: mse %.5f mae %.4f (n=%d)", test["mse"], test["mae"], test["n"])
        for c, m in test["per_condition"].items():
            log.info("  %-22s mse %.5f mae %.4f n=%d", c, m["mse"], m["mae"], m["n"])
    if args.export_dir:
        from .ship import ship_steering

        frame = ds.images[te[0] if len(te) else 0, 0].numpy()
        metrics = {"mse": test.get("mse"), "mae": test.get("mae"), "n": test.get("n"),
                   "per_condition": test.get("per_condition"), "epochs": len(rows)}
        r = ship_steering(model, args.model, args.export_dir, dataset_sha256=ds.labels_sha256,
                          test_metrics=metrics, fixture_frame=frame,
                          dataset_content_sha256=ds.content_sha256)
        result["export"] = r
        log.info("exported %s", r["path"])
    return result


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), train, argv)


if __name__ == "__main__":
    sys.exit(main())
