"""Shared training machinery: LR schedule with an optional wall-clock budget, CSV log, curves,
checkpoints, resume and early stopping, run set-up and the command-line entry point."""
from __future__ import annotations

import csv
import logging
import math
import os
import random
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .errors import CheckpointError, DualdriveError
from .logutil import setup_logging

log = logging.getLogger(__name__)


class Schedule:
    """Linear warm-up then cosine decay to ``final_frac * peak``.

    Progress is the larger of step / total_steps and elapsed / time_budget, so a run with a
    wall-clock budget anneals fully by its deadline even on a busy machine (and then stops).
    """

    def __init__(self, peak_lr: float, total_steps: int, *, warmup_frac: float = 0.05,
                 final_frac: float = 0.01, time_budget_s: float | None = None) -> None:
        self.peak = peak_lr
        self.total = max(1, total_steps)
        self.warm = warmup_frac
        self.final = final_frac
        self.budget = time_budget_s

    @classmethod
    def for_run(cls, args, n_train: int) -> tuple[int, "Schedule"]:
        """Steps per epoch (capped by ``--max-steps-per-epoch``) and the schedule for ``--lr``,
        ``--epochs`` and ``--time-budget-min``."""
        steps_per_epoch = -(-n_train // args.batch_size)
        if args.max_steps_per_epoch:
            steps_per_epoch = min(steps_per_epoch, args.max_steps_per_epoch)
        sched = cls(args.lr, steps_per_epoch * args.epochs,
                    time_budget_s=args.time_budget_min * 60 if args.time_budget_min else None)
        return steps_per_epoch, sched

    def done(self, step: int, elapsed_s: float) -> bool:
        return self.progress(step, elapsed_s) >= 1.0

    def progress(self, step: int, elapsed_s: float) -> float:
        p = step / self.total
        if self.budget:
            p = max(p, elapsed_s / self.budget)
        return min(1.0, p)

    def lr(self, progress: float) -> float:
        if progress < self.warm:
            return self.peak * (0.1 + 0.9 * progress / self.warm)
        q = (progress - self.warm) / max(1e-9, 1 - self.warm)
        return self.peak * (self.final + (1 - self.final) * 0.5 * (1 + math.cos(math.pi * q)))


def set_lr(opt: torch.optim.Optimizer, lr: float) -> None:
    for g in opt.param_groups:
        g["lr"] = lr


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def setup_threads(n: int | None) -> None:
    if n is None:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    torch.set_num_threads(max(1, int(n or 1)))


def start_run(args, out: Path, log: logging.Logger) -> None:
    """Create the run directory, log to the console and <out>/train.log, set the torch threads and
    the seeds, and log the arguments."""
    out.mkdir(parents=True, exist_ok=True)
    setup_logging(args.verbose, str(out / "train.log"))
    setup_threads(args.threads)
    seed_everything(args.seed)
    log.info("args: %s", vars(args))


def batches(steps: int, desc: str, *, no_progress: bool):
    """The batch indices of one epoch, with a tqdm progress bar unless ``no_progress``."""
    it = range(steps)
    if not no_progress:
        from tqdm import tqdm
        it = tqdm(it, desc=desc, unit="batch", mininterval=5.0)
    return it


class CsvLog:
    def __init__(self, path: Path, fields: list[str], *, resume: bool) -> None:
        self.path = path
        self.fields = fields
        if not resume or not path.exists():
            with open(path, "w", newline="") as f:
                csv.writer(f).writerow(fields)

    def append(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt(row.get(k, "")) for k in self.fields])

    def read(self) -> list[dict]:
        with open(self.path, newline="") as f:
            return list(csv.DictReader(f))


def _fmt(v):
    return f"{v:.6g}" if isinstance(v, float) else v


def plot_curves(rows: list[dict], path: Path, title: str, series: list[tuple[str, str]],
                log_y: bool = True) -> None:
    """Plot columns of the CSV log against epoch (series: (column, label))."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        return
    ep = [int(r["epoch"]) for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for col, label in series:
        vals = [float(r[col]) if r.get(col) not in (None, "") else float("nan") for r in rows]
        ax[0].plot(ep, vals, marker="o", ms=3, label=label)
    ax[0].set_xlabel("epoch")
    ax[0].set_title(title)
    if log_y:
        ax[0].set_yscale("log")
    ax[0].grid(alpha=0.3)
    ax[0].legend()
    ax[1].plot(ep, [float(r["lr"]) for r in rows], color="gray")
    ax[1].set_xlabel("epoch")
    ax[1].set_title("learning rate (end of epoch)")
    ax[1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_checkpoint(path: Path, **state) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, *, kind: str, model_name: str | None = None) -> dict:
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint does not exist (nothing to resume); "
                              "run without --resume to start a new run")
    try:
        ck = torch.load(path, map_location="cpu")
    except Exception as e:  # noqa: BLE001 - torch raises many types
        raise CheckpointError(f"{path}: cannot read checkpoint ({e})") from e
    if ck.get("kind") != kind:
        raise CheckpointError(f"{path}: checkpoint kind {ck.get('kind')!r}, expected {kind!r}")
    if model_name is not None and ck.get("model_name") != model_name:
        raise CheckpointError(f"{path}: checkpoint is for model {ck.get('model_name')!r}, "
                              f"expected {model_name!r}")
    return ck


def resume_checkpoint(path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, *,
                      kind: str, model_name: str) -> tuple[dict, int, int, float, int, float]:
    """Restore the model and optimizer from ``last.pt``; returns the checkpoint and the start
    epoch, step, best score, epochs without improvement and elapsed seconds to go on from."""
    ck = load_checkpoint(path, kind=kind, model_name=model_name)
    model.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optimizer"])
    return (ck, ck["epoch"] + 1, ck["step"], ck["best"], ck["bad_epochs"],
            ck.get("elapsed_s", 0.0))


def checkpoint_epoch(out: Path, score: float, best: float, bad: int, *, kind: str,
                     model_name: str, model: torch.nn.Module, opt: torch.optim.Optimizer,
                     epoch: int, step: int, timer: "Timer", args, best_extra: dict,
                     last_extra: dict,
                     scored_model: torch.nn.Module | None = None) -> tuple[float, int]:
    """End of an epoch: a score below ``best`` (by more than 1e-6) writes best.pt and resets the
    epochs without improvement, else they grow by one; last.pt is always written. Returns the new
    (best, bad). ``scored_model`` (default ``model``) is the one the score was measured on and
    best.pt keeps, e.g. the weight average when training keeps one."""
    if score < best - 1e-6:
        best, bad = score, 0
        save_checkpoint(out / "best.pt", kind=kind, model_name=model_name,
                        model=(scored_model or model).state_dict(), epoch=epoch, **best_extra)
    else:
        bad += 1
    save_checkpoint(out / "last.pt", kind=kind, model_name=model_name,
                    model=model.state_dict(), optimizer=opt.state_dict(), epoch=epoch,
                    step=step, best=best, bad_epochs=bad, elapsed_s=timer.elapsed(),
                    **last_extra, args=vars(args))
    return best, bad


def run_cli(parser, train: Callable, argv: list[str] | None) -> int:
    """Parse ``argv`` and train; a DualdriveError is logged and printed, exit status 2."""
    args = parser.parse_args(argv)
    try:
        train(args)
    except DualdriveError as e:
        logging.getLogger("dualdrive").error("%s", e)
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


class Timer:
    def __init__(self, offset: float = 0.0) -> None:
        self.t0 = time.time() - offset

    def elapsed(self) -> float:
        return time.time() - self.t0
