#!/usr/bin/env python3
"""A copy of a generated fleet whose every drive's camera offset is wrong by SECONDS on purpose
(`synth.json`'s `camera_offset_ns` moved; videos and CAN logs linked, not copied): the dataset
built from it has every label SECONDS off its frame, for the misalignment check of
docs/TRAINING.md (a model must learn less from it).

    scripts/models/misalign_fleet.py FLEET OUT [--seconds 2]
"""

import argparse
import json
import os


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("fleet")
    ap.add_argument("out")
    ap.add_argument("--seconds", type=float, default=2.0)
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    for name in sorted(os.listdir(a.fleet)):
        src = os.path.abspath(os.path.join(a.fleet, name))
        dst = os.path.join(a.out, name)
        if not os.path.isdir(src):
            if not os.path.exists(dst):
                os.symlink(src, dst)
            continue
        os.makedirs(dst, exist_ok=True)
        for f in sorted(os.listdir(src)):
            target = os.path.join(dst, f)
            if f == "synth.json":
                doc = json.load(open(os.path.join(src, f)))
                doc["camera_offset_ns"] += int(round(a.seconds * 1e9))
                with open(target, "w") as fh:
                    json.dump(doc, fh, indent=2)
            elif not os.path.exists(target):
                os.symlink(os.path.join(src, f), target)
    print(f"{a.out}: {a.fleet} with every camera offset moved by {a.seconds} s")


if __name__ == "__main__":
    main()
