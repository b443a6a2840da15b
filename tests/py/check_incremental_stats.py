"""The statistics dashflow keeps by differences (OUT/_stats/stats.parquet) against a from-scratch
computation over the dataset as it is on disk, with pyarrow and numpy: per split and label of the
frames table (original frames only) count, mean, std, min, max and the fixed-bin histogram; lead
present as a count of true values; coverage seconds per drive and in all. Exit 1 on a mismatch."""
import sys

import numpy as np
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

BINS = {"speed_kmh": (0.0, 5.0, 32), "yaw_rate_dps": (-40.0, 2.5, 32), "lead_distance_m": (0.0, 5.0, 32),
        "lead_rel_speed_kmh": (-40.0, 2.5, 32)}


def fail(msg):
    print("FAIL:", msg)
    sys.exit(1)


def close(a, b, what):
    if a is None or b is None:
        if a != b:
            fail(f"{what}: {a} != {b}")
    elif not np.isclose(a, b, rtol=1e-9, atol=1e-9):
        fail(f"{what}: dashflow {a} != numpy {b}")


out = sys.argv[1]
rows = {(r["table"], r["group"], r["label"]): r for r in pq.read_table(f"{out}/_stats/stats.parquet").to_pylist()}
want = {}
frames = ds.dataset(f"{out}/frames", format="parquet", partitioning="hive").to_table(
    columns=["split", "augmentation", *BINS, "lead_present"])
orig = frames.filter(pc.is_null(frames["augmentation"]))
for split in sorted(set(orig["split"].to_pylist())):
    t = orig.filter(pc.equal(orig["split"], split))
    for label, (lo, w, n) in BINS.items():
        x = np.array([v for v in t[label].to_pylist() if v is not None], dtype=float)
        k = np.floor((x - lo) / w)
        hist = [int(((k == i)).sum()) for i in range(n)]
        want[("frames", split, label)] = dict(
            count=len(x), mean=x.mean() if len(x) else None, std=x.std(ddof=1) if len(x) > 1 else None,
            min=x.min() if len(x) else None, max=x.max() if len(x) else None, histogram_counts=hist,
            below=int((k < 0).sum()), above=int((k >= n).sum()))
    lp = [v for v in t["lead_present"].to_pylist() if v is not None]
    want[("frames", split, "lead_present")] = dict(count=len(lp), sum=float(sum(lp)))
cov = ds.dataset(f"{out}/coverage", format="parquet", partitioning="hive").to_table().to_pylist()
for m in ["video_s", "can_s", "both_s"]:
    vals = [r[m] for r in cov if r[m] is not None]
    want[("coverage", "all", m)] = dict(count=len(vals), sum=float(sum(vals)))
    for r in cov:
        if r[m] is not None:
            want[("coverage", r["drive"], m)] = dict(count=1, sum=float(r[m]))
for key, w in want.items():
    if w["count"] == 0 and key not in rows:
        continue
    if key not in rows:
        fail(f"no statistics for {key}")
    r = rows[key]
    if r["count"] != w["count"]:
        fail(f"{key}: count {r['count']} != {w['count']}")
    for f in ["mean", "std", "min", "max", "sum"]:
        if f in w:
            close(r[f], w[f], f"{key} {f}")
    for f in ["histogram_counts", "below", "above"]:
        if f in w and r[f] != w[f]:
            fail(f"{key} {f}: {r[f]} != {w[f]}")
extra = [k for k in rows if k[0] in ("frames", "coverage") and k not in want]
if extra:
    fail(f"statistics of what the dataset does not hold: {extra}")
print(f"statistics: {len(rows)} keys; the {len(want)} of frames and coverage equal numpy's from scratch")
