#!/usr/bin/env python3
"""The labels of a real CAN log on a 5 fps grid against an independent decode and numpy.interp.

usage: check_rav4_labels.py OUT LOG DBC

OUT is pipelines/rav4_labels.yaml's output. The log is decoded with cantools (bus 0), each
numeric label is np.interp over its own samples at every grid instant, lead present is held
from the last DSU_CRUISE frame (LEAD_DISTANCE >= 252: no lead car), and labels are null exactly
where the samples around an instant are further apart than 5 of the label's mean periods.
Values must agree within 1e-6; the clips table must hold exactly the full 40 s windows of the
runs of instants covered by CAN (kinematics rows no more than 1 s apart).
"""
import os, sys
import numpy as np
import pyarrow.compute as pc
import pyarrow.dataset as ds

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "scripts", "compare"))
from compare_cantools import load_dbc  # noqa: E402  (the same DBC clean-up as the comparison script)


def ns(text):
    s, _, frac = text.partition(".")
    return int(s) * 1_000_000_000 + int((frac + "000000000")[:9])


def main():
    out, log, dbc = sys.argv[1:4]
    drive = os.path.splitext(os.path.basename(log))[0]
    db = load_dbc(dbc)
    want = {"SPEED": ("SPEED", 1.0, "speed_kmh"), "KINEMATICS": ("YAW_RATE", 1.0, "yaw_rate_dps")}
    ids = {db.get_message_by_name(m).frame_id: m for m in ["SPEED", "KINEMATICS", "DSU_CRUISE"]}
    samples = {k: ([], []) for k in ["speed_kmh", "yaw_rate_dps", "lead_present", "lead_distance_m", "lead_rel_speed_kmh"]}
    with open(log) as f:
        header = f.readline().strip().split(",")
        it, ib, im, id_ = header.index("Time"), header.index("Bus"), header.index("MessageID"), header.index("Message")
        for line in f:
            p = line.strip().split(",")
            if len(p) != len(header) or p[ib] != "0" or int(p[im]) not in ids:
                continue
            name = ids[int(p[im])]
            v = db.get_message_by_name(name).decode(bytes.fromhex(p[id_]), decode_choices=False)
            t = ns(p[it])
            if name in want:
                sig, _, col = want[name]
                samples[col][0].append(t)
                samples[col][1].append(float(v[sig]))
            else:
                lead = v["LEAD_DISTANCE"] < 252
                samples["lead_present"][0].append(t)
                samples["lead_present"][1].append(1.0 if lead else 0.0)
                for col, val in (("lead_distance_m", float(v["LEAD_DISTANCE"])), ("lead_rel_speed_kmh", float(v["REL_SPEED"]) * 3.6)):
                    samples[col][0].append(t)
                    samples[col][1].append(val if lead else np.nan)
    grid = ds.dataset(os.path.join(out, "labels"), format="parquet", partitioning="hive").to_table(
        filter=pc.field("drive") == drive)
    t = np.asarray(grid["can_time"].cast("int64").to_numpy(), dtype=np.int64)
    if len(t) == 0 or np.any(t % 200_000_000) or np.any(np.diff(t) != 200_000_000):
        sys.exit("FAIL: the grid is not every 200 ms on whole periods")
    base = t[0]
    worst, checked = {}, 0
    for col, (st, sv) in samples.items():
        st = np.asarray(st, dtype=np.int64)
        sv = np.asarray(sv)
        order = np.argsort(st, kind="stable")
        st, sv = st[order], sv[order]
        u = np.unique(st)
        gap = int((u[-1] - u[0]) / (len(u) - 1) * 5.0)
        got = grid[col].to_numpy(zero_copy_only=False)
        i = np.searchsorted(st, t, side="right") - 1
        on = (i >= 0) & (st[np.clip(i, 0, None)] == t)
        inside = (i >= 0) & (i + 1 < len(st))
        nxt = np.clip(i + 1, 0, len(st) - 1)
        ok = on | (inside & (st[nxt] - st[np.clip(i, 0, None)] <= gap))
        if col == "lead_present":
            exp = np.where(ok, sv[np.clip(i, 0, None)] > 0.5, False)
            g = np.array([x if x is not None else False for x in got])
            if not np.array_equal(g[ok], exp[ok]) or any(got[k] is not None for k in np.nonzero(~ok)[0]):
                sys.exit(f"FAIL: {col} differs from the held samples")
            lead_now = np.where(ok, exp, False)
            continue
        if col in ("speed_kmh", "yaw_rate_dps"):
            finite = ~np.isnan(sv)
            exp = np.interp((t - base).astype(float), (st[finite] - base).astype(float), sv[finite])
            exp = np.where(ok, exp, np.nan)
        else:
            # Lead fields only with a lead car: interp between lead samples, held where one side
            # has none.
            a, b = sv[np.clip(i, 0, None)], sv[nxt]
            u = np.where(st[nxt] > st[np.clip(i, 0, None)], (t - st[np.clip(i, 0, None)]) / np.maximum(st[nxt] - st[np.clip(i, 0, None)], 1), 0.0)
            lin = a + (b - a) * u
            exp = np.where(on, a, np.where(np.isnan(a), b, np.where(np.isnan(b), a, lin)))
            exp = np.where(ok & lead_now, exp, np.nan)
            lead_samples = ~np.isnan(sv)
            both = ok & lead_now & ~np.isnan(a) & ~np.isnan(b) & ~on
            ref = np.interp((t - base).astype(float), (st[lead_samples] - base).astype(float), sv[lead_samples])
            if np.any(np.abs(ref[both] - exp[both]) > 1e-6):
                sys.exit(f"FAIL: {col}: the two-sided lead values are not numpy.interp over the lead samples")
        g = np.array([np.nan if x is None else x for x in got], dtype=float)
        if not np.array_equal(np.isnan(g), np.isnan(exp)):
            k = np.nonzero(np.isnan(g) != np.isnan(exp))[0][:5]
            sys.exit(f"FAIL: {col} is null at other instants than the gap rule says: {k.tolist()}")
        diff = np.nanmax(np.abs(g - exp)) if np.any(~np.isnan(g)) else 0.0
        if diff > 1e-6:
            sys.exit(f"FAIL: {col} differs from numpy.interp by {diff}")
        worst[col] = diff
        checked += int((~np.isnan(g)).sum())
    span = (t[-1] - t[0]) / 1e9
    clips = ds.dataset(os.path.join(out, "clips"), format="parquet", partitioning="hive").to_table(
        filter=pc.field("drive") == drive)
    rows = np.unique(np.concatenate([np.asarray(samples[c][0], dtype=np.int64) for c in ("speed_kmh", "yaw_rate_dps", "lead_present")]))
    i = np.searchsorted(rows, t, side="right") - 1
    nxt = np.clip(i + 1, 0, len(rows) - 1)
    cov = (i >= 0) & ((rows[np.clip(i, 0, None)] == t) | ((i + 1 < len(rows)) & (rows[nxt] - rows[np.clip(i, 0, None)] <= 1_000_000_000)))
    if not np.array_equal(cov, grid["can_covered"].to_numpy(zero_copy_only=False)):
        sys.exit("FAIL: can_covered differs from the 1 s rule")
    runs, n = [], 0
    for x in cov:
        if x:
            n += 1
        else:
            runs.append(n)
            n = 0
    runs.append(n)
    expected = sum(r // 200 for r in runs)
    print(f"{drive}: {len(t)} instants over {span:.1f} s, {checked} label values equal numpy.interp "
          f"(worst {max(worst.values()):.2e}); {clips.num_rows} clips of 40 s, the labelled runs allow {expected}")
    if clips.num_rows != expected:
        sys.exit(f"FAIL: {clips.num_rows} clips, expected {expected}")


if __name__ == "__main__":
    main()
