"""The command line of the training recipe (`dashflow-train`, or `python -m dashflow_train`):

    dashflow-train --dataset out/dataset --out out/train [--config recipe.yaml] [--KEY VALUE ...]

Every key of `train.Config` is an option (`encoder_epochs` as `--encoder-epochs`; a list takes
several values). Command-line values override the config file's. A run killed part-way resumes
from its last checkpoints when the same command is run again.
"""

import argparse
import dataclasses
import sys

from .train import Config, main


def _parser():
    ap = argparse.ArgumentParser(prog="dashflow-train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", help="a YAML or JSON file of the keys below")
    ap.add_argument("--no-export", action="store_true", help="train only, write no ONNX")
    for f in dataclasses.fields(Config):
        if f.name == "export":
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        flag = "--" + f.name.replace("_", "-")
        if isinstance(default, list) or default is None and f.name == "channels":
            item = float if f.name == "learning_rates" else (int if f.name in ("batch_sizes", "channels", "extra", "blocks") else str)
            ap.add_argument(flag, nargs="+", type=item, help=f"default {default}")
        elif isinstance(default, bool):
            ap.add_argument(flag, type=lambda v: v.lower() in ("1", "true", "yes", "on"), help=f"default {default}")
        else:
            kind = type(default) if default is not None else float
            ap.add_argument(flag, type=kind, help=f"default {default}")
    return ap


def cli(argv=None):
    a = _parser().parse_args(argv)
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
