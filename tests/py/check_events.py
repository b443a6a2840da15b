#!/usr/bin/env python3
"""Checks the events dashflow found on generated drives against the events the generator
scripted, independently of dashflow's own evaluation: reads the `events` table and each drive's
`events.parquet` with pyarrow, matches them itself (same type, overlapping, one to one), and
checks that every scripted stop, hard brake, turn, lane change and overtake is found with start
and end within 0.5 s, and that no found event of those types lacks a scripted one.

A scripted event whose start or end the CAN log does not show (the logger silent for longer
than a signal's gap threshold around it, or the log cut before it) cannot be timed by anyone:
dashflow's evaluation calls those `unobserved` and does not score them. This script checks
from the CAN log itself that each of them is hidden (every other scripted event must be found
on time), so `unobserved` cannot hide a miss. It prints a table per type, and the
evaluation report's table for comparison.

usage: check_events.py OUT DRIVES
"""

import re
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

TYPES = ["stop", "start", "hard_brake", "left_turn", "right_turn", "lane_change_left", "lane_change_right", "overtake"]
TOL_NS = 500_000_000
# A signal is null where its samples are further apart than 5 mean periods: the yaw rate's
# (13.3 Hz) is the shortest, 0.375 s. Any silence of the logger longer than that near an
# event's start or end hides it.
SILENCE_S = 0.37
# Events that cannot hold at once (the default rule set's `exclusive` groups).
GROUPS = [{"left_turn", "right_turn", "lane_change_left", "lane_change_right"}]
# A scripted event is scored where the log shows at least this share of it (as dashflow's
# evaluation: a dropout over a hard brake's braking hides the brake). Shares measured here and on
# dashflow's grid differ by a grid period at each edge of a gap: one left unscored must have had
# under SEEN_SHARE + 0.1 here.
SEEN_SHARE = 0.75


def ints(table):
    return table.cast(pa.schema([pa.field(f.name, pa.int64() if pa.types.is_timestamp(f.type) else f.type) for f in table.schema]))


def visible(times: np.ndarray, t: float) -> bool:
    """Whether the log shows instant t: inside the log, no silence longer than SILENCE_S
    within 0.3 s of it."""
    if len(times) == 0 or t < times[0] or t > times[-1]:
        return False
    lo, hi = np.searchsorted(times, t - 0.3), np.searchsorted(times, t + 0.3)
    window = times[max(lo - 1, 0) : min(hi + 1, len(times))]
    return bool(len(window) >= 2 and np.diff(window).max() <= SILENCE_S)


def can_times_by_id(drive: Path) -> dict:
    """Times (s) of the bus-0 frames of a generated drive's CAN log, per message id."""
    out = {}
    for name in ["can.csv", "can.log"]:
        p = drive / name
        if not p.exists():
            continue
        csv = name == "can.csv"
        # Whole frames only: the malformed lines of a faulty log are no frames.
        frame = r"^(\d+\.\d+),(\d+),(\d+),([0-9a-f]+),\d+$" if csv else r"^\((\d+\.\d+)\) can(\d+) ([0-9A-F]+)#([0-9A-F]+)$"
        for line in p.read_text().splitlines():
            m = re.match(frame, line.strip())
            if m and m.group(2) == "0":
                mid = int(m.group(3)) if csv else int(m.group(3), 16)
                out.setdefault(mid, []).append(float(m.group(1)))
        break
    return {k: np.array(sorted(v)) for k, v in out.items()}


def visible_by_id(by_id: dict, t: float, w: float) -> bool:
    """Whether every message of the rules' signals came without a gap of more than 5 of its
    mean periods from w s before t to w s after."""
    for mid in (180, 36, 869):
        times = by_id.get(mid, np.array([]))
        if len(times) < 2 or t - w < times[0] or t + w > times[-1]:
            return False
        lo, hi = np.searchsorted(times, t - w), np.searchsorted(times, t + w)
        window = times[max(lo - 1, 0) : min(hi + 1, len(times))]
        if np.diff(window).max() > 5 * np.diff(times).mean():
            return False
    return True


def seen_share(by_id: dict, a: float, b: float) -> float:
    """The share of [a, b] (s) where every message of the rules' signals (SPEED, KINEMATICS,
    DSU_CRUISE) came within 5 of its mean periods, as dashflow's grid has them (less where the
    grid may see less)."""
    hidden = []
    for mid in (180, 36, 869):
        t = by_id.get(mid, np.array([]))
        if len(t) < 2:
            return 0.0
        gaps = np.diff(t)
        limit = 5 * gaps.mean()
        for i in np.nonzero(gaps > limit)[0]:
            # Widened by the grid's 100 ms on either side: instants next to a gap may be null.
            lo, hi = max(t[i] - 0.1, a), min(t[i + 1] + 0.1, b)
            if hi > lo:
                hidden.append((lo, hi))
    hidden.sort()
    total, end = 0.0, a
    for lo, hi in hidden:
        lo = max(lo, end)
        if hi > lo:
            total += hi - lo
            end = hi
    return 1.0 - total / max(b - a, 1e-9)


def main() -> None:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    out, drives = Path(args[0]), Path(args[1])
    allow = "--allow-problems" in sys.argv
    want_negatives = int(sys.argv[sys.argv.index("--negatives") + 1]) if "--negatives" in sys.argv else 0
    found = ints(ds.dataset(out / "events", partitioning="hive").to_table()).to_pylist()
    matches = ints(ds.dataset(out / "event_matches", partitioning="hive").to_table()).to_pylist()
    stats = {t: dict(script=0, hidden=0, hit=0, late=0, spurious=0, worst=0.0) for t in TYPES}
    problems = []
    negatives, on_negatives, overlaps = 0, 0, 0
    for d in sorted(p for p in drives.iterdir() if (p / "events.parquet").exists()):
        by_id = can_times_by_id(d)
        times = np.sort(np.concatenate(list(by_id.values()))) if by_id else np.array([])
        script = [r for r in ints(pq.read_table(d / "events.parquet")).to_pylist() if r["event"] in TYPES]
        mine = [r for r in found if r["drive"] == d.name and r["event"] in TYPES]
        unobserved = {
            (m["event"], m["reference_start"]) for m in matches if m["drive"] == d.name and m["outcome"] == "unobserved" and m["reference_start"] is not None
        }
        used = set()
        hidden_spans = []
        for s in script:
            st = stats[s["event"]]
            st["script"] += 1
            # dashflow leaves out what its source did not observe; the log must hide it.
            if (s["event"], s["start"]) in unobserved:
                st["hidden"] += 1
                hidden_spans.append((s["start"], s["end"]))
                # Shown for certain: every signal's messages without a gap within 0.45 s of the
                # start and the end (dashflow wants 0.3 s on its grid).
                shown = all(visible_by_id(by_id, s[k] / 1e9, 0.45) for k in ("start", "end"))
                if shown and seen_share(by_id, s["start"] / 1e9, s["end"] / 1e9) >= SEEN_SHARE + 0.1:
                    problems.append(f"{d.name}: {s['event']} at {s['start']}: the log shows it but dashflow did not score it")
                continue
            cands = [
                (i, f) for i, f in enumerate(mine) if i not in used and f["event"] == s["event"] and f["start"] <= s["end"] and s["start"] <= f["end"]
            ]
            if not cands:
                problems.append(f"{d.name}: {s['event']} {s['start']}..{s['end']} not found")
                continue
            i, f = max(cands, key=lambda c: min(c[1]["end"], s["end"]) - max(c[1]["start"], s["start"]))
            used.add(i)
            err = max(abs(f["start"] - s["start"]), abs(f["end"] - s["end"]))
            st["hit"] += 1
            st["worst"] = max(st["worst"], err / 1e9)
            if err > TOL_NS:
                st["late"] += 1
                problems.append(f"{d.name}: {s['event']} found {(f['start'] - s['start']) / 1e9:+.2f} s / {(f['end'] - s['end']) / 1e9:+.2f} s off")
        for i, f in enumerate(mine):
            if i in used:
                continue
            if any(f["start"] <= b and a <= f["end"] for a, b in hidden_spans):
                continue
            # Found where the log hides what the script did (its data end inside another event).
            near_hidden = any(
                f["start"] <= r["end"] and r["start"] <= f["end"] and not (visible(times, r["start"] / 1e9) and visible(times, r["end"] / 1e9))
                for r in ints(pq.read_table(d / "events.parquet")).to_pylist()
            )
            if near_hidden:
                continue
            stats[f["event"]]["spurious"] += 1
            problems.append(f"{d.name}: spurious {f['event']} {f['start']}..{f['end']}")
        # No found event on a manoeuvre that is none (all found events, matched or not: a
        # scripted event never overlaps a negative but the stop a creep is part of).
        reference = ints(pq.read_table(d / "events.parquet")).to_pylist()
        for n in (r for r in reference if r.get("negative")):
            negatives += 1
            for f in found:
                if f["drive"] == d.name and f["start"] < n["end"] and n["start"] < f["end"]:
                    if f["event"] == "stop" and n["event"] == "creep":
                        continue
                    on_negatives += 1
                    problems.append(f"{d.name}: {f['event']} on the {n['event']} at {n['start']}..{n['end']}")
        drive_found = [f for f in found if f["drive"] == d.name]
        for i, f in enumerate(drive_found):
            for g in drive_found[i + 1 :]:
                if f["event"] != g["event"] and any({f["event"], g["event"]} <= grp for grp in GROUPS) and f["start"] < g["end"] and g["start"] < f["end"]:
                    overlaps += 1
                    problems.append(f"{d.name}: {f['event']} and {g['event']} at once ({f['start']}..{f['end']}, {g['start']}..{g['end']})")
    print(f"{'event':<18} {'scripted':>8} {'hidden':>6} {'found':>5} {'>0.5s':>5} {'spurious':>8} {'worst s':>7}")
    for t, st in stats.items():
        print(f"{t:<18} {st['script']:>8} {st['hidden']:>6} {st['hit']:>5} {st['late']:>5} {st['spurious']:>8} {st['worst']:>7.2f}")
    print((out / "event_matches" / "_report.md").read_text())
    spurious = sum(s["spurious"] for s in stats.values())
    print(f"problems: {len(problems)} (spurious {spurious}, on negatives {on_negatives} of {negatives}, exclusive overlaps {overlaps})")
    if allow:
        print("\n".join(problems))
        return
    assert negatives >= want_negatives, f"{negatives} negatives, wanted {want_negatives}"
    total = sum(s["script"] for s in stats.values())
    hidden = sum(s["hidden"] for s in stats.values())
    assert total >= 100, f"only {total} scripted events"
    assert hidden <= total * 0.2, f"{hidden} of {total} scripted events hidden by the logs"
    assert all(stats[t]["script"] - stats[t]["hidden"] >= 5 for t in TYPES), stats
    if problems:
        sys.exit("\n".join(problems))


if __name__ == "__main__":
    main()
