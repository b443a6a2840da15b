#!/usr/bin/env python3
"""Independent check of a dataset built from generated drives, against their truth.

usage: check_synth_dataset.py OUT DRIVES

OUT holds the tables of tests/it/dataset.rs's pipeline: `frames` (clips, split above drive),
`clips`, `labelled` (every frame, without pixels), `kinematics`; DRIVES the `dashflow synth`
folders (synth.json, ground_truth.parquet, the DBC). Checked with pyarrow, numpy and cantools
only, never with dashflow's code:

- every labelled frame's burned-in counter is the drive frame the truth says was shown at its
  CAN time (camera time = CAN time + camera_offset_ns);
- each label equals the CAN samples around the frame, interpolated linearly (lead present held),
  within one quantisation step of the DBC, and the truth within that plus the interpolation
  error, which is printed; lead fields null exactly where no lead car, never 252;
- `labelled` means every label's samples around the frame lie within 5 of its mean periods;
  `can_covered` that the kinematics rows around it (any label) lie within 1 s;
- the clips are exactly the full 200-frame windows of the runs of consecutive frames covered by
  CAN (a frame 200 ms after the one before);
- no drive in two splits, and each drive's split is the documented hash draw;
- flipped clips: pixels mirrored exactly, yaw negated exactly, the rest equal; reversed clips:
  frames in reverse order, lead present and distance kept exactly, the others null.
"""
import json, os, sys
import numpy as np
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import cantools

FPS_OUT = 5
PERIOD = 200_000_000
CLIP = 200
GAP_PERIODS = 5.0
CAN_GAP = 1_000_000_000
LABELS = ["speed_kmh", "yaw_rate_dps", "lead_present", "lead_distance_m", "lead_rel_speed_kmh"]


def fail(msg):
    sys.exit("FAIL: " + msg)


def table(out, name, columns=None, filt=None):
    return ds.dataset(os.path.join(out, name), format="parquet", partitioning="hive").to_table(columns=columns, filter=filt)


def ns(col):
    return np.asarray(col.cast("int64").to_numpy(zero_copy_only=False), dtype=np.int64)


def read_counter(rgb, width, height):
    """dashflow.synth.render's burned-in frame number, read the documented way."""
    block_h, block_w = height / 24.0, width / 2.0 / 20
    y = int(block_h / 2)
    n = 0
    for bit in range(20):
        x = int((bit + 0.5) * block_w)
        l = int(rgb[y, x].astype(int).sum()) // 3
        if l <= 70:
            n = n << 1
        elif l >= 185:
            n = n << 1 | 1
        else:
            return None
    return n


def draw(salt, drive):
    """The split stage's documented draw: FNV-1a 64, splitmix64 finaliser, top 53 bits."""
    m = (1 << 64) - 1
    h = 0xCBF29CE484222325
    for b in salt.encode() + b"\0" + drive.encode():
        h ^= b
        h = (h * 0x100000001B3) & m
    h ^= h >> 30
    h = (h * 0xBF58476D1CE4E5B9) & m
    h ^= h >> 27
    h = (h * 0x94D049BB133111EB) & m
    h ^= h >> 31
    return (h >> 11) / float(1 << 53)


def samples(kin, label):
    """(times, values) of one label's samples; lead fields: NaN where a row says no lead car."""
    t = ns(kin["time"])
    lp = kin["lead_present"].to_numpy(zero_copy_only=False)
    if label == "lead_present":
        ok = np.array([v is not None for v in lp])
        return t[ok], np.array([1.0 if v else 0.0 for v in lp[ok]])
    v = kin[label].to_numpy(zero_copy_only=False).astype(float)
    if label in ("lead_distance_m", "lead_rel_speed_kmh"):
        nolead = np.array([x is False for x in lp])
        v = np.where(nolead, np.nan, v)
        ok = ~np.isnan(v) | nolead
    else:
        ok = ~np.isnan(v)
    order = np.argsort(t[ok], kind="stable")
    return t[ok][order], v[ok][order]


def threshold(t):
    u = np.unique(t)
    return int((u[-1] - u[0]) / (len(u) - 1) * GAP_PERIODS) if len(u) > 1 else 0


def bracket(t, x, gap):
    """Index of the sample at or before x and after it, or None where x is not takeable."""
    i = np.searchsorted(t, x, side="right") - 1
    if i >= 0 and t[i] == x:
        return i, None
    if i < 0 or i + 1 >= len(t) or t[i + 1] - t[i] > gap:
        return None
    return i, i + 1


def main():
    out, drives_dir = sys.argv[1], sys.argv[2]
    db = cantools.database.load_file(os.path.join(drives_dir, "dashflow_synth.dbc"))
    q = {
        "speed_kmh": db.get_message_by_name("SPEED").get_signal_by_name("SPEED").scale,
        "yaw_rate_dps": db.get_message_by_name("KINEMATICS").get_signal_by_name("YAW_RATE").scale,
        "lead_distance_m": db.get_message_by_name("DSU_CRUISE").get_signal_by_name("LEAD_DISTANCE").scale,
        "lead_rel_speed_kmh": db.get_message_by_name("DSU_CRUISE").get_signal_by_name("REL_SPEED").scale * 3.6,
    }
    labelled_all = table(out, "labelled")
    clips = table(out, "clips")
    worst = {l: 0.0 for l in LABELS}
    checked = 0
    drives = sorted(d for d in os.listdir(drives_dir) if os.path.isdir(os.path.join(drives_dir, d)))
    for drive in drives:
        meta = json.load(open(os.path.join(drives_dir, drive, "synth.json")))
        if "video" not in meta:
            continue
        offset, vstart, src_fps = meta["camera_offset_ns"], meta["video"]["start_ns"], meta["video"]["fps"]
        truth = pq.read_table(os.path.join(drives_dir, drive, "ground_truth.parquet"))
        tt = ns(truth["time"])
        kin = table(out, "kinematics", filt=pc.field("drive") == drive)
        series = {l: samples(kin, l) for l in LABELS}
        gaps = {l: threshold(series[l][0]) for l in LABELS}
        fr = labelled_all.filter(pc.field("drive") == drive)
        can_t = ns(fr["can_time"])
        flags = fr["labelled"].to_numpy(zero_copy_only=False)
        covered = fr["can_covered"].to_numpy(zero_copy_only=False)
        rows_t = np.unique(ns(kin["time"]))
        mine_cov = np.array([bracket(rows_t, x, CAN_GAP) is not None for x in can_t])
        if not np.array_equal(mine_cov, covered):
            fail(f"{drive}: `can_covered` differs from the independent rule at {np.nonzero(mine_cov != covered)[0][:5].tolist()}")
        # Labelled, independently: every label takeable (lead fields only with a lead car).
        mine = []
        for k, x in enumerate(can_t):
            ok = all(bracket(series[l][0], x, gaps[l]) is not None for l in ("speed_kmh", "yaw_rate_dps", "lead_present"))
            if ok:
                i, _ = bracket(series["lead_present"][0], x, gaps["lead_present"])
                if series["lead_present"][1][i] > 0.5:
                    for l in ("lead_distance_m", "lead_rel_speed_kmh"):
                        b = bracket(series[l][0], x, gaps[l])
                        ok = ok and b is not None and not all(np.isnan(series[l][1][j]) for j in b if j is not None)
            mine.append(ok)
        mine = np.array(mine)
        if not np.array_equal(mine, flags):
            bad = np.nonzero(mine != flags)[0][:5]
            fail(f"{drive}: `labelled` differs from the independent rule at frames {bad.tolist()}")
        # Each labelled frame's labels against the CAN samples and the truth.
        for l in LABELS:
            vals = fr[l].to_numpy(zero_copy_only=False)
            t_s, v_s = series[l]
            truth_v = truth[l].to_numpy(zero_copy_only=False).astype(float)
            for k in np.nonzero(flags)[0]:
                x = can_t[k]
                got = vals[k]
                lead = series["lead_present"][1][bracket(series["lead_present"][0], x, gaps["lead_present"])[0]] > 0.5
                if l in ("lead_distance_m", "lead_rel_speed_kmh") and not lead:
                    if got is not None and not (isinstance(got, float) and np.isnan(got)):
                        fail(f"{drive}: {l} is {got} at frame {k} without a lead car")
                    continue
                i, j = bracket(t_s, x, gaps[l])
                if l == "lead_present":
                    want = v_s[i] > 0.5
                    if bool(got) != want:
                        fail(f"{drive}: lead_present {got} at frame {k}, the last sample says {want}")
                    # The sample says what the truth was at its own time.
                    if want != (np.interp(t_s[i], tt, truth_v) > 0.5):
                        fail(f"{drive}: the lead_present sample at {t_s[i]} differs from the truth")
                    continue
                # What the CAN samples say, linearly (a no-lead side holds the other).
                ends = [e for e in (i, j) if e is not None and not np.isnan(v_s[e])]
                if j is None or len(ends) == 1:
                    want = v_s[ends[0]]
                    chord = np.interp(t_s[ends[0]], tt, truth_v)
                else:
                    u = (x - t_s[i]) / (t_s[j] - t_s[i])
                    want = v_s[i] + (v_s[j] - v_s[i]) * u
                    a, b = np.interp(t_s[i], tt, truth_v), np.interp(t_s[j], tt, truth_v)
                    chord = a + (b - a) * u
                if abs(got - want) > 1e-9 * max(1.0, abs(want)):
                    fail(f"{drive}: {l} {got} at frame {k}, the samples interpolate to {want}")
                if got == 252.0:
                    fail(f"{drive}: {l} is the 252 sentinel at frame {k}")
                tr = np.interp(x, tt, truth_v)
                interp_err = abs(chord - tr)
                if abs(got - tr) > q[l] + interp_err + 1e-9:
                    fail(f"{drive}: {l} {got} at frame {k}: truth {tr}, beyond one step {q[l]} + interpolation {interp_err}")
                worst[l] = max(worst[l], abs(got - tr))
        checked += int(flags.sum())
        # Clips: the full windows of runs of consecutive frames covered by CAN.
        runs, cur, prev = [], [], None
        for k in range(len(can_t)):
            joins = covered[k] and prev is not None and PERIOD // 2 < can_t[k] - prev <= PERIOD * 3 // 2
            if covered[k] and not joins:
                if cur:
                    runs.append(cur)
                cur = []
            if covered[k]:
                cur.append(can_t[k])
                prev = can_t[k]
            else:
                if cur:
                    runs.append(cur)
                cur, prev = [], None
        if cur:
            runs.append(cur)
        want = sorted(r[w * CLIP] for r in runs for w in range(len(r) // CLIP))
        mine_clips = clips.filter((pc.field("drive") == drive) & pc.field("augmentation").is_null())
        got = sorted(ns(mine_clips["start_can_time"]).tolist())
        if got != want:
            fail(f"{drive}: clips start at {got}, the labelled runs allow {want}")
        splits = set(clips.filter(pc.field("drive") == drive)["split"].to_pylist())
        if len(splits) > 1:
            fail(f"{drive}: clips in splits {splits}")
        # Frames of the clips: the counter, and the split of the drive.
        frames = table(out, "frames", columns=["can_time", "time", "pixels", "split", "augmentation"],
                       filt=(pc.field("drive") == drive) & pc.field("augmentation").is_null())
        fsplits = set(frames["split"].to_pylist())
        if (splits or fsplits) and fsplits != splits:
            fail(f"{drive}: frames in splits {fsplits}, clips in {splits}")
        expected_split = "train" if draw("", drive) < 0.86 else "validation"
        if splits and splits != {expected_split}:
            fail(f"{drive}: split {splits}, the documented draw gives {expected_split}")
        shape = json.loads(frames.schema.field("pixels").metadata[b"dashflow.shape"])
        px = frames["pixels"].to_numpy(zero_copy_only=False) if frames.num_rows else []
        for k, (x, raw) in enumerate(zip(ns(frames["can_time"]), px)):
            d = x + offset - vstart
            i = d * src_fps // 1_000_000_000
            while (i + 1) * 1_000_000_000 // src_fps <= d:
                i += 1
            while i * 1_000_000_000 // src_fps > d:
                i -= 1
            rgb = np.frombuffer(raw, dtype=np.uint8).reshape(shape)
            c = read_counter(rgb, shape[1], shape[0])
            if c != i:
                fail(f"{drive}: the frame at CAN time {x} shows counter {c}, the truth says frame {i}")
        print(f"{drive}: offset {offset / 1e9:+.3f} s, {int(flags.sum())} of {len(flags)} frames labelled, {int(covered.sum())} covered by CAN, "
              f"{len(runs)} blocks, {len(got)} clips ({splits or '-'}), {frames.num_rows} clip frames' counters ok")
    check_augmented(out)
    check_description(out)
    print(f"labels of {checked} frames within one DBC step plus interpolation error; worst |label - truth|: "
          + ", ".join(f"{l} {worst[l]:.4f}" for l in LABELS if l != "lead_present"))


def check_description(out):
    """frames/_dataset.json against the tables themselves."""
    d = json.load(open(os.path.join(out, "frames", "_dataset.json")))
    if d["fps"] != FPS_OUT or d["frame"]["shape"] != [256, 256, 3]:
        fail(f"_dataset.json: fps {d['fps']}, shape {d['frame']['shape']}")
    clips = table(out, "clips")
    for split, v in d["splits"].items():
        c = clips.filter((pc.field("split") == split) & pc.field("augmentation").is_null())
        if v["clips"] != c.num_rows or v["frames"] != c.num_rows * CLIP:
            fail(f"_dataset.json: split {split} has {v['clips']} clips, {v['frames']} frames; the clips table {c.num_rows}")
        if abs(v["hours"] - c.num_rows * CLIP / FPS_OUT / 3600) > 1e-12:
            fail(f"_dataset.json: split {split} hours {v['hours']}")
        f = table(out, "frames", columns=LABELS, filt=(pc.field("split") == split) & pc.field("augmentation").is_null())
        for l in ("speed_kmh", "yaw_rate_dps", "lead_distance_m"):
            x = f[l].drop_null().to_numpy()
            st = v["labels"][l]
            if st["count"] != len(x) or abs(st["mean"] - x.mean()) > 1e-9 or abs(st["std"] - x.std(ddof=1)) > 1e-6:
                fail(f"_dataset.json: {split} {l} count/mean/std {st['count']} {st['mean']} {st['std']}, numpy {len(x)} {x.mean()} {x.std(ddof=1)}")
            h = st["histogram"]
            if sum(h["counts"]) + h["below"] + h["above"] != len(x):
                fail(f"_dataset.json: {split} {l} histogram does not add up")
            inside = (x >= h["edges"][0]) & (x < h["edges"][-1])
            want, _ = np.histogram(x[inside], bins=h["edges"])
            if want.tolist() != h["counts"]:
                fail(f"_dataset.json: {split} {l} histogram {h['counts']} != numpy {want.tolist()}")
            # The statistics the run kept by differences, written into the same description.
            kept = d["statistics_by_differences"][split][l]
            if kept["count"] != len(x) or abs(kept["mean"] - x.mean()) > 1e-9 or abs(kept["std"] - x.std(ddof=1)) > 1e-6:
                fail(f"_dataset.json: {split} {l} statistics_by_differences {kept}, numpy {len(x)} {x.mean()} {x.std(ddof=1)}")
    print(f"_dataset.json: {sorted((k, v['clips']) for k, v in d['splits'].items())} agree with the tables")


def check_augmented(out):
    cols = ["clip_id", "clip_frame", "augmentation", "origin_clip", "pixels"] + LABELS
    t = table(out, "frames", columns=cols)
    shape = json.loads(t.schema.field("pixels").metadata[b"dashflow.shape"])
    orig = {}
    for r in t.filter(pc.field("augmentation").is_null()).to_pylist():
        orig[(r["clip_id"], r["clip_frame"])] = r
    n_flip = n_rev = 0
    for r in t.filter(pc.field("augmentation").is_valid()).to_pylist():
        src_id = r["origin_clip"]
        if r["augmentation"] == "flip":
            o = orig[(src_id, r["clip_frame"])]
            a = np.frombuffer(o["pixels"], np.uint8).reshape(shape)
            b = np.frombuffer(r["pixels"], np.uint8).reshape(shape)
            if not np.array_equal(a[:, ::-1, :], b):
                fail(f"{r['clip_id']} frame {r['clip_frame']}: pixels are not the mirror of the origin's")
            if r["yaw_rate_dps"] != -o["yaw_rate_dps"]:
                fail(f"{r['clip_id']}: yaw {r['yaw_rate_dps']} is not -{o['yaw_rate_dps']}")
            for l in ("speed_kmh", "lead_present", "lead_distance_m", "lead_rel_speed_kmh"):
                if r[l] != o[l]:
                    fail(f"{r['clip_id']}: flip changed {l}")
            n_flip += 1
        elif r["augmentation"] == "reverse":
            o = orig[(src_id, CLIP - 1 - r["clip_frame"])]
            if r["pixels"] != o["pixels"]:
                fail(f"{r['clip_id']} frame {r['clip_frame']}: not the origin's frame {CLIP - 1 - r['clip_frame']}")
            if (r["lead_present"], r["lead_distance_m"]) != (o["lead_present"], o["lead_distance_m"]):
                fail(f"{r['clip_id']}: reversal changed the lead fields")
            for l in ("speed_kmh", "yaw_rate_dps", "lead_rel_speed_kmh"):
                if r[l] is not None:
                    fail(f"{r['clip_id']}: reversal kept {l}")
            n_rev += 1
        else:
            fail(f"unknown augmentation {r['augmentation']}")
    print(f"augmented: {n_flip} flipped frames mirrored with yaw negated, {n_rev} reversed frames with the two lead fields only")


if __name__ == "__main__":
    main()
