"""dualdrive-make-test-models: write untrained models with the final architecture and metadata.

For the Rust runtime's tests before (or without) real training: every model gets freshly
initialised weights (seeded), the same input/output names, shapes and metadata keys as the trained
models, and golden fixtures in models/fixtures/.
"""
from __future__ import annotations

import argparse
import logging
import sys

import torch

from .detector import MobileNetSSD
from .logutil import setup_logging
from .models import build_steering_model
from .ship import ship_detector, ship_steering

log = logging.getLogger("dualdrive.make_test_models")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="dualdrive-make-test-models",
        description="Export untrained (randomly initialised, seeded) PilotNet, modified PilotNet "
                    "and detector ONNX files with the final interfaces, plus golden fixtures.")
    p.add_argument("--models-dir", default="models",
                   help="where to write *.onnx and fixtures/ (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="weight initialisation seed")
    p.add_argument("--only", choices=["pilotnet", "pilotnet_modified", "detector"],
                   action="append", help="export only this model (repeatable)")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    setup_logging(args.verbose)
    names = args.only or ["pilotnet", "pilotnet_modified", "detector"]
    untrained = {"untrained": True}
    for name in names:
        torch.manual_seed(args.seed)
        if name == "detector":
            r = ship_detector(MobileNetSSD(), args.models_dir, dataset_sha256="none",
                              test_metrics=untrained)
        else:
            r = ship_steering(build_steering_model(name), name, args.models_dir,
                              dataset_sha256="none", test_metrics=untrained)
        log.info("%s: %s", name, r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
