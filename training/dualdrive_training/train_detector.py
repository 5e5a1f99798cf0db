"""dualdrive-train-detector: train the MobileNet-SSD vehicle detector on a dataset's COCO boxes.

Uses the same split by drive as the steering models (same --seed, --test-fraction), SSD
matching (IoU 0.5 + best anchor per box), smooth-L1 + cross-entropy with 3:1 hard negatives,
Adam with warm-up + cosine schedule, augmentation with p=0.5 (zoom, flip, brightness).
Writes last.pt / best.pt, log.csv, curves.png and metrics.json (mAP@0.5, recall/precision for
in-lane vehicles within 40 m) to --out.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from . import data as D
from .detection_data import augment_detection, load_targets
from .detector import (SECOND_LOOK, DetectorConfig, MobileNetSSD, evaluate_detections,
                       postprocess, ssd_loss)
from .errors import CheckpointError, DualdriveError
from .ship import DETECTOR_MEAN, DETECTOR_STD
from .trainutil import (CsvLog, Schedule, Timer, batches, checkpoint_epoch, load_checkpoint,
                        plot_curves, resume_checkpoint, run_cli, set_lr, start_run)

log = logging.getLogger("dualdrive.train_detector")
FIELDS = ["epoch", "train_loss", "train_cls", "train_box", "val_loss", "val_mAP50", "lr",
          "epoch_s", "elapsed_s", "samples"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dualdrive-train-detector",
        description=__doc__.split("\n\n")[0] + " See training/README.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", required=True, type=Path,
                   help="dataset directory with labels.csv, frames/ and detections.json")
    p.add_argument("--out", type=Path, default=Path("runs/detector"), help="run directory")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--time-budget-min", type=float, default=None,
                   help="wall-clock budget: the LR schedule anneals by then and training stops")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=3e-3, help="peak learning rate (Adam)")
    p.add_argument("--weight-decay", type=float, default=1e-5)
    p.add_argument("--width-mult", type=float, default=0.5, help="MobileNet width multiplier")
    p.add_argument("--aug-prob", type=float, default=0.5)
    p.add_argument("--patience", type=int, default=8)
    p.add_argument("--test-fraction", type=float, default=15 / 80)
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--max-frames", type=int, default=None,
                   help="use at most this many frames (whole drives, all conditions)")
    p.add_argument("--empty-frame-share", type=float, default=0.25,
                   help="keep at most this share of frames without vehicles in training")
    p.add_argument("--max-steps-per-epoch", type=int, default=None)
    p.add_argument("--eval-every", type=int, default=2, help="compute val mAP every N epochs")
    p.add_argument("--score-threshold", type=float, default=0.5,
                   help="detection threshold for the in-lane recall/precision")
    p.add_argument("--neg-iou", type=float, default=None,
                   help="ignore zone: anchors whose best IoU with a box is in [NEG_IOU, 0.5) are "
                        "neither positive nor negative (RetinaNet uses 0.4); default: no zone, "
                        "every anchor under 0.5 is a negative (torchvision SSD)")
    p.add_argument("--oversample-in-lane", type=int, default=1, metavar="N",
                   help="repeat each training frame with an in-lane vehicle within 40 m N times "
                        "per epoch (the vehicles braking depends on: mostly seen from behind, "
                        "without the headlights that make oncoming ones easy)")
    p.add_argument("--window-share", type=_share, default=0.0, metavar="P",
                   help="show this share of the training samples as brake-proc's second look "
                        "sees them: --window magnified to the whole input (size and centre "
                        "jittered 3%%), so the detector learns that view's cars and non-cars; "
                        "0 = full frames only")
    p.add_argument("--window", type=_window, default=SECOND_LOOK, metavar="X1,Y1,X2,Y2",
                   help="the magnified window of --window-share (normalised; brake-proc's "
                        "--second-look default)")
    p.add_argument("--input-scale", type=_scale, default=1.0, metavar="S",
                   help="the detector's input is the frame resized S times (1.6: 120x160 -> "
                        "192x256, bilinear as brake-proc resizes): far cars get S times the "
                        "pixels in every feature map, at about S^2 the compute")
    p.add_argument("--extra-train", type=Path, action="append", default=[], metavar="DIR",
                   help="another dataset (with detections.json) whose frames only join the "
                        "training set (repeatable); validation and test stay --data's drives")
    p.add_argument("--freeze-bn", choices=["auto", "yes", "no"], default="auto",
                   help="keep the BatchNorm statistics fixed while training (their scale and "
                        "shift still learn); auto = yes when --init is an .onnx file, whose "
                        "folded BatchNorm has no batch statistics left")
    p.add_argument("--init", type=Path, default=None,
                   help="initialise from a checkpoint (ours, or a COCO-pretrained state_dict); "
                        "tensors are matched by name and shape, 3-channel first convs are "
                        "summed to 1 channel")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue from <out>/last.pt")
    p.add_argument("--export-dir", type=Path, default=None,
                   help="after training, export detector.onnx + fixtures into this directory")
    p.add_argument("--cache-dir", type=Path, default=None)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _number_in(lo: float, hi: float):
    """An argparse type: a number in [lo, hi], or an error naming the value and the range."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{text} is outside [{lo:g}, {hi:g}]")
        return v
    return parse


_share = _number_in(0.0, 1.0)
_scale = _number_in(0.5, 3.0)


def scaled_hw(height: int, width: int, scale: float) -> tuple[int, int]:
    """The detector input size for frames of ``height`` x ``width`` resized ``scale`` times."""
    return max(1, round(height * scale)), max(1, round(width * scale))


def _window(text: str) -> tuple[float, float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected four numbers X1,Y1,X2,Y2") from None
    if len(v) != 4 or not (0 <= v[0] < v[2] <= 1 and 0 <= v[1] < v[3] <= 1):
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected X1,Y1,X2,Y2 with 0 <= X1 < X2 <= 1 and 0 <= Y1 < Y2 <= 1")
    return v  # type: ignore[return-value]


def init_from(model: torch.nn.Module, path: Path) -> tuple[int, int]:
    """Load matching tensors from ``path``; returns (loaded, skipped). A shipped ``.onnx``
    (BatchNorm folded into the convolutions) loads whole, with identity BatchNorm statistics."""
    if path.suffix == ".onnx":
        from .onnx_init import load_onnx_weights

        load_onnx_weights(model, path, input_shape=(1, model.cfg.in_channels,
                                                    *model.cfg.input_hw))
        n = len(model.state_dict())
        return n, 0
    if not path.is_file():
        raise CheckpointError(f"{path}: --init checkpoint does not exist")
    try:
        ck = torch.load(path, map_location="cpu")
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{path}: cannot read checkpoint ({e})") from e
    sd = ck.get("model", ck.get("state_dict", ck)) if isinstance(ck, dict) else None
    if not isinstance(sd, dict):
        raise CheckpointError(f"{path}: no state_dict found (keys: model, state_dict or flat)")
    own = model.state_dict()
    loaded, skipped = 0, 0
    new = {}
    for k, v in sd.items():
        k2 = k[len("module."):] if k.startswith("module.") else k
        if k2 in own and isinstance(v, torch.Tensor):
            if v.shape == own[k2].shape:
                new[k2] = v
                loaded += 1
                continue
            if v.dim() == 4 and v.shape[1] == 3 and own[k2].shape[1] == 1 and \
                    v.shape[0] == own[k2].shape[0] and v.shape[2:] == own[k2].shape[2:]:
                new[k2] = v.sum(dim=1, keepdim=True)  # RGB conv -> gray conv
                loaded += 1
                continue
        skipped += 1
    model.load_state_dict(new, strict=False)
    log.info("--init %s: loaded %d tensors, skipped %d (name/shape mismatch)", path, loaded,
             skipped)
    if loaded == 0:
        raise CheckpointError(f"{path}: no tensor matches the detector (wrong architecture?)")
    return loaded, skipped


def to_det_input(x01: torch.Tensor, input_hw: tuple[int, int] | None = None) -> torch.Tensor:
    """Normalised detector input; frames of another size are first resized to ``input_hw``
    (half-pixel bilinear, brake-proc's "stretch" resize)."""
    if input_hw is not None and tuple(x01.shape[-2:]) != tuple(input_hw):
        x01 = F.interpolate(x01, size=tuple(input_hw), mode="bilinear", align_corners=False)
    return ((x01 - DETECTOR_MEAN) / DETECTOR_STD).contiguous(memory_format=torch.channels_last)


@torch.no_grad()
def run_eval(model: MobileNetSSD, images: torch.Tensor, targets: list[dict], idx: np.ndarray,
             batch: int = 256, score_thr: float = 0.5, neg_iou: float | None = None,
             conditions: np.ndarray | None = None) -> tuple[float, dict]:
    model.eval()
    dets, gts, losses = [], [], []
    for s in range(0, len(idx), batch):
        ii = idx[s:s + batch]
        x = to_det_input(images[ii].float() / 255.0, model.cfg.input_hw)
        cls, reg = model(x)
        tg = [targets[i] for i in ii]
        lc, lb = ssd_loss(cls, reg, tg, model.anchors, neg_iou_threshold=neg_iou)
        losses.append(float(lc + lb) * len(ii))
        dets.extend(postprocess(cls, reg, model.anchors, score_thresh=0.05))
        gts.extend(tg)
    conds = [str(conditions[i]) for i in idx] if conditions is not None else None
    metrics = evaluate_detections(dets, gts, score_thr=score_thr, conditions=conds)
    metrics["at_thresholds"] = {
        f"{t:.1f}": {k: v for k, v in evaluate_detections(dets, gts, score_thr=t,
                                                          conditions=conds).items()
                     if k.startswith("in_lane")}
        for t in (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)}
    return sum(losses) / max(1, len(idx)), metrics


def oversample_in_lane(train_idx: np.ndarray, targets: list[dict], repeat: int,
                       near_m: float = 40.0) -> np.ndarray:
    """The training indices with every frame that shows an in-lane vehicle within ``near_m``
    repeated ``repeat`` times (``repeat`` <= 1: unchanged)."""
    if repeat <= 1:
        return train_idx
    near = np.array([bool((targets[i]["in_lane"] & (targets[i]["distance"] <= near_m)).any())
                     for i in train_idx], dtype=bool)
    extra = np.repeat(train_idx[near], repeat - 1)
    return np.sort(np.concatenate([train_idx, extra]))


def train(args: argparse.Namespace) -> dict:
    out: Path = args.out
    start_run(args, out, log)
    ds = D.load_dataset(args.data, cache_dir=args.cache_dir or out / "cache",
                        max_frames=args.max_frames, show_progress=not args.no_progress)
    targets = load_targets(args.data, ds.frames, ds.width, ds.height)
    tr, va, te = D.split_by_drive(ds.drives, ds.conditions, test_fraction=args.test_fraction,
                                  val_fraction=args.val_fraction, seed=args.seed, ticks=ds.ticks)
    if args.extra_train:
        extras = [D.load_dataset(p, cache_dir=args.cache_dir or out / "cache",
                                 show_progress=not args.no_progress) for p in args.extra_train]
        for e in extras:
            targets = targets + load_targets(e.root, e.frames, e.width, e.height)
        ds, extra_idx = D.with_training_only(ds, extras)
        tr = np.concatenate([tr, extra_idx])
        log.info("--extra-train: %d frames from %s join the training set", len(extra_idx),
                 ", ".join(str(p) for p in args.extra_train))
    has = np.array([len(t["boxes"]) > 0 for t in targets])
    rng = np.random.default_rng(args.seed)
    empty = tr[~has[tr]]
    n_keep_empty = int(args.empty_frame_share / max(1e-9, 1 - args.empty_frame_share)
                       * has[tr].sum())
    if len(empty) > n_keep_empty:
        tr = np.sort(np.concatenate([tr[has[tr]], rng.choice(empty, n_keep_empty, replace=False)]))
    n_boxes = sum(len(targets[i]["boxes"]) for i in tr)
    log.info("frames: train %d (%d boxes), val %d, test %d", len(tr), n_boxes, len(va), len(te))
    if len(tr) == 0:
        raise DualdriveError(f"{args.data}: no training frames after the split by drive")
    tr_epoch = oversample_in_lane(tr, targets, args.oversample_in_lane)
    if len(tr_epoch) > len(tr):
        log.info("in-lane vehicles within 40 m: %d frames repeated %dx -> %d samples per epoch",
                 (len(tr_epoch) - len(tr)) // (args.oversample_in_lane - 1),
                 args.oversample_in_lane, len(tr_epoch))

    model = MobileNetSSD(DetectorConfig(width_mult=args.width_mult,
                                        input_hw=scaled_hw(ds.height, ds.width,
                                                           args.input_scale)))
    if args.init and not args.resume:
        init_from(model, args.init)
    freeze_bn = args.freeze_bn == "yes" or (
        args.freeze_bn == "auto" and args.init is not None and args.init.suffix == ".onnx")
    if freeze_bn:
        log.info("BatchNorm statistics frozen (--freeze-bn %s)", args.freeze_bn)
    model = model.to(memory_format=torch.channels_last)
    n_params = sum(p.numel() for p in model.parameters())
    log.info("detector: %d parameters, %d anchors, feature maps %s", n_params,
             len(model.anchors), model.anchor_spec.feature_maps)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    steps_per_epoch, sched = Schedule.for_run(args, len(tr_epoch))
    start_epoch, step, best, bad, elapsed0 = 1, 0, float("inf"), 0, 0.0
    if args.resume:
        _, start_epoch, step, best, bad, elapsed0 = resume_checkpoint(
            out / "last.pt", model, opt, kind="detection", model_name="detector")
        log.info("resumed from %s at epoch %d", out / "last.pt", start_epoch)
    csvlog = CsvLog(out / "log.csv", FIELDS, resume=args.resume)
    timer = Timer(elapsed0)
    gen = torch.Generator().manual_seed(args.seed * 1000 + start_epoch)
    stopped = "max epochs"
    lr = args.lr
    for epoch in range(start_epoch, args.epochs + 1):
        if sched.done(step, timer.elapsed()):
            stopped = "time budget / schedule done"
            break
        model.train()
        if freeze_bn:
            for m in model.modules():
                if isinstance(m, torch.nn.BatchNorm2d):
                    m.eval()
        t_ep = Timer()
        perm = torch.from_numpy(tr_epoch)[torch.randperm(len(tr_epoch), generator=gen)]
        it = batches(steps_per_epoch, f"detector epoch {epoch}", no_progress=args.no_progress)
        tot = tc = tb = 0.0
        n = 0
        for b in it:
            idx = perm[b * args.batch_size:(b + 1) * args.batch_size].tolist()
            x01 = ds.images[idx].float().div_(255.0)
            x01, tg = augment_detection(x01, [targets[i] for i in idx], p=args.aug_prob,
                                        generator=gen, window=args.window,
                                        window_share=args.window_share)
            lr = sched.lr(sched.progress(step, timer.elapsed()))
            set_lr(opt, lr)
            cls, reg = model(to_det_input(x01, model.cfg.input_hw))
            lc, lb = ssd_loss(cls, reg, tg, model.anchors, neg_iou_threshold=args.neg_iou)
            loss = lc + lb
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            tot += float(loss) * len(idx)
            tc += float(lc) * len(idx)
            tb += float(lb) * len(idx)
            n += len(idx)
            if hasattr(it, "set_postfix"):
                it.set_postfix(loss=f"{tot / n:.3f}", lr=f"{lr:.2e}")
            if sched.done(step, timer.elapsed()):
                break
        val_loss, val_map = float("nan"), float("nan")
        if len(va):
            last = sched.done(step, timer.elapsed()) or epoch == args.epochs
            if epoch % args.eval_every == 0 or last:
                val_loss, vm = run_eval(model, ds.images, targets, va,
                                        score_thr=args.score_threshold, neg_iou=args.neg_iou)
                val_map = vm["mAP@0.5"]
            else:
                val_loss, _ = _val_loss(model, ds.images, targets, va, neg_iou=args.neg_iou)
        row = {"epoch": epoch, "train_loss": tot / max(1, n), "train_cls": tc / max(1, n),
               "train_box": tb / max(1, n), "val_loss": val_loss, "val_mAP50": val_map, "lr": lr,
               "epoch_s": t_ep.elapsed(), "elapsed_s": timer.elapsed(), "samples": n}
        csvlog.append(row)
        log.info("epoch %d: train %.4f (cls %.4f box %.4f) val loss %.4f mAP50 %.4f lr %.2e "
                 "(%.0f s)", epoch, row["train_loss"], row["train_cls"], row["train_box"],
                 val_loss, val_map, lr, row["epoch_s"])
        score = val_loss if len(va) else row["train_loss"]
        best, bad = checkpoint_epoch(out, score, best, bad, kind="detection",
                                     model_name="detector", model=model, opt=opt, epoch=epoch,
                                     step=step, timer=timer, args=args,
                                     best_extra={"width_mult": args.width_mult,
                                                 "input_hw": list(model.cfg.input_hw)},
                                     last_extra={"width_mult": args.width_mult,
                                                 "input_hw": list(model.cfg.input_hw)})
        plot_curves(csvlog.read(), out / "curves.png", "detector: SSD loss",
                    [("train_loss", "train (augmented)"), ("val_loss", "validation")])
        if bad >= args.patience:
            stopped = f"early stopping (no improvement for {bad} epochs)"
            break
    log.info("training stopped: %s", stopped)
    if (out / "best.pt").is_file():
        model.load_state_dict(load_checkpoint(out / "best.pt", kind="detection")["model"])
    test = {}
    if len(te):
        test_loss, test = run_eval(model, ds.images, targets, te, score_thr=args.score_threshold,
                                   neg_iou=args.neg_iou, conditions=ds.conditions)
        test["loss"] = test_loss
        test["n_frames"] = int(len(te))
        log.info("test: mAP@0.5 %.4f, in-lane<=40m recall %.3f precision %.3f (n=%d)",
                 test["mAP@0.5"], test["in_lane_40m_recall"], test["in_lane_40m_precision"],
                 test["in_lane_40m_gt"])
    rows = csvlog.read()
    # The boxes are part of the detector's data: a re-labelled dataset is a different one.
    content_sha = D.combine_sha256(ds.content_sha256,
                                   *[D.sha256_file(Path(d) / "detections.json")
                                     for d in [args.data, *args.extra_train]])
    result = {"model": "detector", "parameters": n_params, "anchors": len(model.anchors),
              "width_mult": args.width_mult, "input_hw": list(model.cfg.input_hw), "dataset": str(args.data),
              "extra_train": [str(p) for p in args.extra_train],
              "dataset_sha256": ds.labels_sha256,
              "dataset_content_sha256": content_sha,
              "frames": {"train": int(len(tr)), "val": int(len(va)), "test": int(len(te))},
              "epochs_run": len(rows), "stopped": stopped, "train_time_s": timer.elapsed(),
              "mean_epoch_s": float(np.mean([float(r["epoch_s"]) for r in rows])) if rows else None,
              "test": test, "torch": torch.__version__, "threads": torch.get_num_threads()}
    (out / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    if args.export_dir:
        from .ship import ship_detector

        frame = ds.images[te[0] if len(te) else 0, 0].numpy()
        keep = ("mAP@0.5", "AP@0.5", "in_lane_40m_recall", "in_lane_40m_precision",
                "in_lane_40m_gt", "score_threshold", "n_frames")
        metrics = {k: test.get(k) for k in keep} | {"epochs": len(rows)}
        r = ship_detector(model, args.export_dir, dataset_sha256=ds.labels_sha256,
                          test_metrics=metrics, fixture_frame=frame,
                          dataset_content_sha256=content_sha)
        result["export"] = r
        log.info("exported %s", r["path"])
    return result


@torch.no_grad()
def _val_loss(model, images, targets, idx, batch: int = 256, neg_iou: float | None = None):
    model.eval()
    tot = 0.0
    for s in range(0, len(idx), batch):
        ii = idx[s:s + batch]
        cls, reg = model(to_det_input(images[ii].float() / 255.0, model.cfg.input_hw))
        lc, lb = ssd_loss(cls, reg, [targets[i] for i in ii], model.anchors,
                          neg_iou_threshold=neg_iou)
        tot += float(lc + lb) * len(ii)
    return tot / max(1, len(idx)), None


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), train, argv)


if __name__ == "__main__":
    sys.exit(main())
