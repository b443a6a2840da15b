#!/usr/bin/env python3
"""Checks `dashflow stats OUT --plot DIR` against an independent computation.

usage: check_stats.py OUT DIR TABLE [--clips N]

- every label figure DIR/<label>.png is a valid PNG of 1200 x 480 (and, with --clips N, N clip
  figures clip_*.png of 1200 x 960);
- DIR/report.md holds, per split and label, the count, mean, std (ddof 1), min and max that
  numpy computes over the original (not augmented) rows of OUT/TABLE read with pyarrow, the
  frames per histogram bin, and for lead_present the frames with and without a lead car.
"""
import re, struct, sys, zlib

import numpy as np
import pyarrow.compute as pc
import pyarrow.dataset as ds

out, plots, table = sys.argv[1], sys.argv[2], sys.argv[3]
clips = int(sys.argv[sys.argv.index("--clips") + 1]) if "--clips" in sys.argv else 0
LABELS = ["speed_kmh", "yaw_rate_dps", "lead_present", "lead_distance_m", "lead_rel_speed_kmh"]
BINS = {"speed_kmh": (0.0, 5.0), "yaw_rate_dps": (-40.0, 2.5), "lead_distance_m": (0.0, 5.0), "lead_rel_speed_kmh": (-40.0, 2.5)}


def png_size(path):
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path}: not a PNG"
    pos, size, chunks = 8, None, []
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        assert zlib.crc32(kind + body) == crc, f"{path}: bad CRC in {kind}"
        if kind == b"IHDR":
            size = struct.unpack(">II", body[:8])
        chunks.append(kind)
        pos += 12 + n
    assert chunks[-1] == b"IEND", f"{path}: no IEND"
    # The picture is not blank: its pixel data decompresses to more than one colour.
    raw = zlib.decompress(b"".join(data_chunks(data)))
    assert len(set(raw[1:4096])) > 2, f"{path}: blank"
    return size


def data_chunks(data):
    pos = 8
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        if data[pos + 4:pos + 8] == b"IDAT":
            yield data[pos + 8:pos + 8 + n]
        pos += 12 + n


import os
for label in LABELS:
    size = png_size(os.path.join(plots, f"{label}.png"))
    assert size == (1200, 480), (label, size)
figs = sorted(f for f in os.listdir(plots) if f.startswith("clip_") and f.endswith(".png"))
assert len(figs) == clips, (figs, clips)
for f in figs:
    assert png_size(os.path.join(plots, f)) == (1200, 960), f

report = open(os.path.join(plots, "report.md")).read()
t = ds.dataset(os.path.join(out, table), partitioning="hive").to_table()
if "augmentation" in t.column_names:
    t = t.filter(pc.is_null(t["augmentation"]))
fmt = lambda x: f"{x:.3f}"
checked = 0
for split in sorted(set(t["split"].to_pylist())):
    s = t.filter(pc.equal(t["split"], split))
    for label in LABELS:
        col = s[label].drop_null()
        if label == "lead_present":
            v = np.array(col.to_pylist(), dtype=bool)
            row = f"| {split} | {len(v)} | {int(v.sum())} | {int((~v).sum())} |"
            assert row in report, f"{row} not in the report"
            checked += 1
            continue
        v = np.array(col.to_pylist(), dtype=float)
        if len(v) == 0:
            continue
        row = f"| {split} | {len(v)} | {fmt(v.mean())} | {fmt(v.std(ddof=1))} | {fmt(v.min())} | {fmt(v.max())} |"
        assert row in report, f"{label}: {row} not in the report"
        lo, w = BINS[label]
        k = np.floor((v - lo) / w)
        counts = np.bincount(k[(k >= 0) & (k < 32)].astype(int), minlength=32)
        section = report[report.index(f"## {label} "):]
        section = section[:section.index("\n## ") if "\n## " in section else len(section)]
        header = [h.strip() for h in re.search(r"\| bin \|(.*)\|\n", section).group(1).split("|")]
        col_i = header.index(split)
        for i in range(32):
            m = re.search(r"\| \[" + re.escape(f"{lo + w * i:g}") + r", [^)]*\) \|(.*)\|\n", section)
            got = int(m.group(1).split("|")[col_i].strip())
            assert got == counts[i], (label, split, i, got, counts[i])
        checked += 1
print(f"stats: {checked} label statistics and their histograms equal numpy's; {len(LABELS)} label figures and {len(figs)} clip figures are valid PNGs")
