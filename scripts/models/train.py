#!/usr/bin/env python3
"""Trains the models on a dataset that `pipelines/dataset.yaml` wrote and exports them to ONNX
for `pipelines/bench_trained.yaml` (docs/TRAINING.md): the same as `dashflow-train`, in the
training environment where the set-up installed the `dashflow_train` package
(`scripts/setup.sh --train` makes `.venv-train`).

    .venv-train/bin/python scripts/models/train.py --dataset out/dataset --out out/train [--KEY VALUE ...]
"""

from dashflow_train.cli import cli

if __name__ == "__main__":
    cli()
