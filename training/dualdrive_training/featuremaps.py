"""dualdrive-feature-maps: the paper's Fig. 3 - an input frame and the feature maps of the second
convolution layer, one row per driving condition, as a PNG grid."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
import torch

from . import data as D
from .errors import DualdriveError
from .logutil import setup_logging
from .models import STEERING_MODELS, build_steering_model, second_conv_output
from .trainutil import load_checkpoint

log = logging.getLogger("dualdrive.featuremaps")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dualdrive-feature-maps", description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", required=True, type=Path, help="dataset directory")
    p.add_argument("--model", required=True, choices=sorted(STEERING_MODELS))
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="a best.pt/last.pt from dualdrive-train-steering (default: untrained)")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--maps", type=int, default=12, help="feature maps shown per condition")
    p.add_argument("--max-frames", type=int, default=None,
                   help="frames to load when looking for one frame per condition (default all)")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="decoded-frame cache of a training run (e.g. training/runs/cache)")
    p.add_argument("--seed", type=int, default=0, help="which frame per condition (random pick)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def render(model: torch.nn.Module, frames: dict[str, np.ndarray], out: Path, maps: int,
           title: str) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    model = model.eval().to(memory_format=torch.contiguous_format)
    conds = sorted(frames)
    rows = len(conds)
    cols = 1 + maps
    fig, axes = plt.subplots(rows, cols, figsize=(1.6 * cols + 1.2, 1.35 * rows + 0.6),
                             squeeze=False)
    for r, c in enumerate(conds):
        img = frames[c]
        x = D.to_input(torch.from_numpy(img).view(1, 1, *img.shape))
        with torch.no_grad():
            fm = second_conv_output(model, x)[0]
        # show the most active maps (mean activation over this condition's frame)
        order = fm.mean(dim=(1, 2)).argsort(descending=True)[:maps].tolist()
        axes[r, 0].imshow(img, cmap="gray", vmin=0, vmax=255)
        axes[r, 0].set_ylabel(c.replace("/", "\n"), fontsize=7, rotation=0, ha="right",
                              va="center")
        for k in range(maps):
            ax = axes[r, 1 + k]
            if k < len(order):
                ax.imshow(fm[order[k]].numpy(), cmap="viridis")
                if r == 0:
                    ax.set_title(f"ch {order[k]}", fontsize=7)
        for ax in axes[r]:
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].set_title("input", fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        ds = D.load_dataset(args.data, max_frames=args.max_frames, show_progress=False,
                            cache_dir=args.cache_dir)
        model = build_steering_model(args.model)
        label = "untrained"
        if args.checkpoint:
            ck = load_checkpoint(args.checkpoint, kind="steering", model_name=args.model)
            model.load_state_dict(ck["model"])
            label = f"{args.checkpoint} (epoch {ck.get('epoch')})"
        rng = np.random.default_rng(args.seed)
        frames = {}
        for c in sorted(set(ds.conditions.tolist())):
            idx = np.nonzero(ds.conditions == c)[0]
            frames[c] = ds.images[int(rng.choice(idx)), 0].numpy()
        render(model, frames, args.out, args.maps,
               f"{args.model}: second conv layer feature maps - {label}")
        log.info("wrote %s", args.out)
    except DualdriveError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
