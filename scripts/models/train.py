#!/usr/bin/env python3
"""Trains the paper's models on a dataset that `pipelines/dataset.yaml` wrote and exports them
to ONNX for `pipelines/bench_trained.yaml` (see docs/TRAINING.md). Runs in the project's
training environment (`scripts/setup.sh --train` makes `.venv-train`):

    .venv-train/bin/python scripts/models/train.py --dataset out/dataset --out out/train \
        [--config train.yaml] [--encoders frame pair] [--batch-sizes 1 2] \
        [--learning-rates 1e-3 1e-5] [--epochs 10] [--minutes M] [--seed 0] [--device cpu|cuda]

Command-line values override the config file's. A run killed part-way resumes from its last
epoch's checkpoint when the same command is run again.
"""

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from dashflow_train.train import Config, main  # noqa: E402


def cli():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", help="a YAML or JSON file of the keys below (and channels, blocks, hidden, window)")
    ap.add_argument("--dataset")
    ap.add_argument("--out")
    ap.add_argument("--encoders", nargs="+", help="frame (the paper's) and/or pair (two frames stacked)")
    ap.add_argument("--heads", nargs="+")
    ap.add_argument("--batch-sizes", nargs="+", type=int)
    ap.add_argument("--learning-rates", nargs="+", type=float)
    ap.add_argument("--epochs", type=int)
    ap.add_argument("--minutes", type=float, help="stop each run before an epoch that would end after this")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--device", help="cpu or cuda")
    ap.add_argument("--threads", type=int, help="CPU threads (default: all cores)")
    ap.add_argument("--window", type=int, help="train on windows of this many frames of each clip")
    ap.add_argument("--schedule", help="constant (the paper's) or cosine (decay to 0 over the epochs)")
    ap.add_argument("--no-export", action="store_true")
    a = ap.parse_args()
    overrides = {k: v for k, v in vars(a).items() if k not in ("config", "no_export")}
    if a.no_export:
        overrides["export"] = False
    try:
        main(Config.load(a.config, **overrides))
    except (ValueError, RuntimeError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    cli()
