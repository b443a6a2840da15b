#!/usr/bin/env python3
"""Runs the Python examples of the docs against a built dataset, as a reader would.

usage: run_doc_examples.py OUT README DATASET_MD

- the README block after `<!-- load-clip -->`, as a script with OUT as its argument: it must
  print a [T, 3, H, W] video and [T, 5] labels;
- the `DashflowClips` class of docs/DATASET.md after `<!-- torch-dataset -->`: with torch if
  it is installed, else with a stand-in for `torch.from_numpy` and `torch.utils.data.Dataset`
  (what runs is then the class's pyarrow and numpy code).
"""
import re, subprocess, sys, types


def block(path, marker):
    text = open(path).read()
    m = re.search(re.escape(marker) + r"\s*```python\n(.*?)```", text, re.S)
    if not m:
        sys.exit(f"FAIL: no python block after {marker} in {path}")
    return m.group(1)


def main():
    out, readme, dataset_md = sys.argv[1:4]
    r = subprocess.run([sys.executable, "-c", block(readme, "<!-- load-clip -->"), out], capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"FAIL: the README example failed:\n{r.stderr}")
    if "(200, 3, 256, 256) (200, 5)" not in r.stdout:
        sys.exit(f"FAIL: the README example printed {r.stdout!r}")
    print("README example:", r.stdout.strip())
    try:
        import torch  # noqa: F401
        real = True
    except ImportError:
        real = False
        torch = types.ModuleType("torch")
        torch.from_numpy = lambda a: a
        utils = types.ModuleType("torch.utils")
        data = types.ModuleType("torch.utils.data")
        data.Dataset = object
        utils.data = data
        torch.utils = utils
        sys.modules.update({"torch": torch, "torch.utils": utils, "torch.utils.data": data})
    scope = {}
    exec(block(dataset_md, "<!-- torch-dataset -->"), scope)
    cls = scope["DashflowClips"]
    train, originals = cls(out, "train"), cls(out, "train", augmented=False)
    if len(train) != 3 * len(originals) or len(originals) == 0:
        sys.exit(f"FAIL: {len(train)} training clips with augmentation, {len(originals)} without")
    video, labels, clip = train[0]
    if tuple(video.shape) != (200, 3, 256, 256) or tuple(labels.shape) != (200, 5):
        sys.exit(f"FAIL: item 0 is {tuple(video.shape)}, {tuple(labels.shape)}")
    print(f"DashflowClips ({'torch' if real else 'stand-in for torch'}): {len(train)} training clips "
          f"({len(originals)} originals), item 0 {clip}: {tuple(video.shape)}, {tuple(labels.shape)}")


if __name__ == "__main__":
    main()
