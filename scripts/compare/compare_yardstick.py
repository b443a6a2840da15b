#!/usr/bin/env python3
"""The CPU recipe's benchmark beside the yardstick (`../shared/yardsticks/train_probe.py`, a
plain CNN over two stacked frames that is not project code) on the same dataset, as the training
issue asks: one row per model, the validation split's lead present accuracy and the skills of
speed, yaw rate and lead distance.

    scripts/compare/compare_yardstick.py OUT [--res 96] [--epochs 10] [--yardstick PATH] [--log FILE]

OUT is the output folder of scripts/models/cpu_recipe.sh (its dataset/ and bench/). The
yardstick runs in the training environment (.venv-train) on OUT/dataset; its last epoch's line
is its row. Prints a Markdown table, recipe rows first, with the yardstick's time beside it.
"""

import argparse
import json
import os
import re
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
KEYS = [("accuracy_lead_present", "lead present"), ("skill_speed_kmh", "speed skill"),
        ("skill_yaw_rate_dps", "yaw rate skill"), ("skill_lead_distance_m", "lead distance skill")]


def recipe_rows(out):
    report = json.load(open(os.path.join(out, "bench", "metrics", "_report.json")))
    val = report["splits"]["validation"]
    rows = {m: [s.get(k) for k, _ in KEYS] for m, s in val.items() if isinstance(s, dict) and "skill_speed_kmh" in s}
    majority = max((s["mean_predictor"]["accuracy_lead_present"] for s in val.values() if isinstance(s, dict) and "mean_predictor" in s), default=None)
    return rows, majority


def yardstick(dataset, res, epochs, path, log):
    py = os.path.join(ROOT, ".venv-train", "bin", "python")
    t0 = time.monotonic()
    text = subprocess.run([py, path, dataset, str(res), str(epochs)], check=True, capture_output=True, text=True).stdout
    seconds = time.monotonic() - t0
    if log:
        with open(log, "w") as f:
            f.write(text)
    last = [line for line in text.splitlines() if line.startswith("epoch ")][-1]
    got = {k: float(v) for k, v in re.findall(r"(speed|yaw|lead_dist) skill (-?[\d.]+)", last)}
    acc = float(re.search(r"lead acc ([\d.]+)", last).group(1))
    return [acc, got["speed"], got["yaw"], got["lead_dist"]], seconds


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out")
    ap.add_argument("--res", type=int, default=96)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--yardstick", default=os.path.join(ROOT, "..", "shared", "yardsticks", "train_probe.py"))
    ap.add_argument("--log", help="write the yardstick's own output here")
    a = ap.parse_args()
    if not os.path.isfile(a.yardstick):
        sys.exit(f"error: {a.yardstick}: no yardstick (the shared folder beside the repository)")
    rows, majority = recipe_rows(a.out)
    yard, seconds = yardstick(os.path.join(a.out, "dataset"), a.res, a.epochs, a.yardstick, a.log)
    fmt = lambda v: "–" if v is None else f"{v:.3f}"
    print("| Model | " + " | ".join(t for _, t in KEYS) + " |")
    print("|---|" + "---:|" * len(KEYS))
    for m, v in rows.items():
        print(f"| {m} | " + " | ".join(fmt(x) for x in v) + " |")
    best = [max((v[i] for v in rows.values() if v[i] is not None), default=None) for i in range(len(KEYS))]
    print("| **recipe, best** | " + " | ".join(f"**{fmt(x)}**" for x in best) + " |")
    print(f"| yardstick ({a.epochs} epochs at {a.res}, {seconds / 60:.1f} min) | " + " | ".join(fmt(x) for x in yard) + " |")
    print(f"\nMajority class of lead present on these frames: {fmt(majority)}")
    beaten = [t for (_, t), b, y in zip(KEYS, best, yard) if b is None or b < y]
    print("the recipe's best matches or beats the yardstick on every attribute" if not beaten
          else f"the yardstick is ahead on: {', '.join(beaten)}")


if __name__ == "__main__":
    main()
