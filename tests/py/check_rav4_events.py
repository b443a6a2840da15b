#!/usr/bin/env python3
"""Checks the events dashflow found on the real RAV4 logs (pipelines/rav4_events.yaml) against
what their speed and yaw traces show. The reference times were read off cantools' decode of
the `following` log (reference/rav4_2020-02-03_following.cantools.parquet, bus 0, SPEED and
KINEMATICS.YAW_RATE sorted by time, in seconds from the log's first frame at
1580765471.677 s): SPEED reads 0.00 from 49.46 s to 74.16 s; the next SPEED frame comes 1.44 s
later, at 75.60 s (1.35 km/h: the car pulled away unseen in that pause); before the stop the
car slows from 25.9 km/h at 42 s (braking from about 43.5 s); after it, it speeds up to
45.8 km/h at 92 s and holds that. |YAW_RATE| never exceeds 1.05 deg/s in the log (a heading
change of at most a few degrees in any 5 s), and in the `parked` log the car never moves.
This script recomputes those facts from the reference decode before checking the events.

usage: check_rav4_events.py OUT DATA
"""

import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

T0 = 1580765471.677


def trace(data: Path, message: str, signal: str):
    t = pq.read_table(data / "reference" / "rav4_2020-02-03_following.cantools.parquet").to_pydict()
    time = np.array([x.timestamp() if hasattr(x, "timestamp") else x for x in t["time"]], dtype=float)
    k = (np.array(t["bus"]) == 0) & (np.array(t["message"]) == message) & (np.array(t["signal"]) == signal)
    o = np.argsort(time[k], kind="stable")
    return time[k][o] - T0, np.array(t["value"], dtype=float)[k][o]


def main() -> None:
    out, data = Path(sys.argv[1]), Path(sys.argv[2])
    st, sv = trace(data, "SPEED", "SPEED")
    zero = st[sv == 0]
    assert abs(zero[0] - 49.46) < 0.02 and abs(zero[-1] - 74.16) < 0.02, (zero[0], zero[-1])
    after = st[st > zero[-1]][0]
    assert abs(after - 75.60) < 0.02, after
    _, yv = trace(data, "KINEMATICS", "YAW_RATE")
    assert np.abs(yv).max() <= 1.05, np.abs(yv).max()

    t = ds.dataset(out / "events", partitioning="hive").to_table()
    t = t.cast(pa.schema([pa.field(f.name, pa.int64() if pa.types.is_timestamp(f.type) else f.type) for f in t.schema]))
    rows = t.to_pylist()
    for r in rows:
        print(r["drive"], r["event"], round(r["start"] / 1e9 - T0, 2), round(r["end"] / 1e9 - T0, 2), r["peak"], r["open_start"], r["open_end"])
    following = [r for r in rows if r["drive"] == "rav4_2020-02-03_following"]
    s = lambda r: (r["start"] / 1e9 - T0, r["end"] / 1e9 - T0)
    stops = [s(r) for r in following if r["event"] == "stop"]
    starts = [s(r) for r in following if r["event"] == "start"]
    assert len(stops) == 1 and len(starts) == 1, (stops, starts)
    (a, b), (c, d) = stops[0], starts[0]
    # The stop: from the braking (after 42 s, before the standstill) over the whole standstill
    # to the end of the pull-away (speed steady again from 92 s).
    assert 42.0 <= a <= 49.46 and 88.0 <= b <= 94.0, stops
    # The start: in the SPEED pause in which the car left rest, or right after it.
    assert 74.16 <= c <= 75.9 and 88.0 <= d <= 94.0, starts
    turns = [r for r in rows if "turn" in r["event"] or "lane_change" in r["event"] or r["event"] == "hard_brake"]
    assert not turns, turns
    parked = [r for r in rows if r["drive"] == "rav4_2020-03-02_parked_buffer-header"]
    # At rest all along: one stop, open at both ends (under way where the log starts and ends).
    assert [(r["event"], r["open_start"], r["open_end"]) for r in parked] == [("stop", True, True)], parked
    print("RAV4 events as the traces have them")


if __name__ == "__main__":
    main()
