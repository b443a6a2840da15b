#!/usr/bin/env python3
"""How far the benchmark's validation MSEs are from the training script's own, for the models of
one cell of the grid: `OUT/train/validation.json` against `OUT/bench/metrics/_report.json` (the
output folder of scripts/models/cpu_recipe.sh). Prints the largest relative difference and the
frame counts, and exits 1 when a score differs by more than 1 % or a count at all.

    scripts/models/agreement.py OUT [--cell b1_lr1e-3]
"""

import argparse
import json
import os
import sys


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out")
    ap.add_argument("--cell", default="b1_lr1e-3")
    a = ap.parse_args()
    mine = json.load(open(os.path.join(a.out, "train", "validation.json")))
    bench = json.load(open(os.path.join(a.out, "bench", "metrics", "_report.json")))["splits"]["validation"]
    worst, bad, scores = 0.0, [], 0
    for run, doc in mine.items():
        if not run.endswith("_" + a.cell):
            continue
        for model, got in doc["models"].items():
            for key, value in got.items():
                if not key.startswith("mse_") or value is None:
                    continue
                theirs = bench[model][key]
                rel = abs(value - theirs) / max(abs(theirs), 1e-12)
                worst, scores = max(worst, rel), scores + 1
                n = "n_" + key[4:]
                if rel > 0.01 or got[n] != bench[model][n]:
                    bad.append(f"{model} {key}: training {value:.6g} ({got[n]} frames), benchmark {theirs:.6g} ({bench[model][n]} frames)")
    print(f"{scores} validation MSEs of the cell {a.cell}: the benchmark within {worst:.2g} (relative) of the training script's, frame counts {'equal' if not bad else 'checked'}")
    for line in bad:
        print(line)
    sys.exit(1 if bad or not scores else 0)


if __name__ == "__main__":
    main()
