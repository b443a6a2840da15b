#!/usr/bin/env python3
"""Compare dashflow's CAN reading + decoding with cantools on the same log, on one core.

usage: scripts/compare/compare_cantools.py [--dbc DBC] [--log LOG] [--repeat N]
Defaults: the real RAV4 log and strym DBC of ../shared/data (or the demo drive when that is
absent). Both sides read every line of the strym CSV and decode every frame whose id the DBC
knows, all signals, on all buses, into (time, bus, id, signal, value) rows; each is timed over
the whole file, best of N, pinned to CPU 0. frames/s = lines in the file / seconds.
Two measurements: read + decode (text to values), and the decode step alone on frames already
parsed (cantools' `Message.decode` against dashflow's decode + signals table). Prints both
rates and ratios (target: dashflow >= 100x cantools).
"""
import argparse, os, re, subprocess, sys, tempfile, time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def load_dbc(path):
    """A DBC through cantools. strym's rav4 DBCs carry a VAL_ table for a signal that does not
    exist, which cantools refuses: such tables are dropped first."""
    import cantools
    text = open(path, encoding="latin-1").read()
    pairs, cur = set(), None
    for l in text.splitlines():
        m = re.match(r"\s*BO_\s+(\d+)", l)
        if m:
            cur = m.group(1)
        m = re.match(r"\s*SG_\s+(\w+)", l)
        if m and cur is not None:
            pairs.add((cur, m.group(1)))
    keep = [l for l in text.splitlines()
            if not (l.startswith("VAL_ ") and len(l.split()) > 2 and tuple(l.split()[1:3]) not in pairs)]
    with tempfile.NamedTemporaryFile("w", suffix=".dbc", delete=False) as f:
        f.write("\n".join(keep))
    return cantools.database.load_file(f.name, strict=False)


def cantools_decode(dbc, log):
    db = load_dbc(dbc)
    by_id = {m.frame_id: m for m in db.messages}
    # Decode step alone, on frames already parsed (what `dashflow bench-decode` reports as decode).
    frames = []
    with open(log) as f:
        header = f.readline().strip().split(",")
        it, ib, im, id_ = header.index("Time"), header.index("Bus"), header.index("MessageID"), header.index("Message")
        for line in f:
            p = line.strip().split(",")
            if len(p) == len(header):
                try:
                    frames.append((float(p[it]), int(p[ib]), int(p[im]), bytes.fromhex(p[id_])))
                except ValueError:
                    pass
    t0 = time.perf_counter()
    rows = []
    for t, bus, fid, data in frames:
        m = by_id.get(fid)
        if m is None:
            continue
        try:
            vals = m.decode(data, decode_choices=False, scaling=True, allow_truncated=True)
        except Exception:
            continue
        for s, v in vals.items():
            rows.append((t, bus, fid, s, v))
    decode_s = time.perf_counter() - t0
    del rows
    t0 = time.perf_counter()
    lines = values = 0
    rows = []
    with open(log) as f:
        header = f.readline().strip().split(",")
        it, ib, im, id_ = header.index("Time"), header.index("Bus"), header.index("MessageID"), header.index("Message")
        for line in f:
            lines += 1
            p = line.strip().split(",")
            if len(p) != len(header):
                continue
            m = by_id.get(int(p[im]))
            if m is None:
                continue
            try:
                vals = m.decode(bytes.fromhex(p[id_]), decode_choices=False, scaling=True, allow_truncated=True)
            except Exception:
                continue
            t, bus = float(p[it]), int(p[ib])
            for s, v in vals.items():
                rows.append((t, bus, m.frame_id, s, v))
            values += len(vals)
    return lines, values, time.perf_counter() - t0, decode_s


def main():
    ap = argparse.ArgumentParser()
    shared = os.path.join(ROOT, "..", "shared", "data")
    if os.path.isdir(shared):
        dbc = os.path.join(shared, "dbc", "strym_toyota_rav4_2019.dbc")
        log = os.path.join(shared, "can", "rav4_2020-02-03_following.csv")
    else:
        dbc = os.path.join(ROOT, "pipelines", "demo", "dashflow_demo.dbc")
        log = os.path.join(ROOT, "pipelines", "demo", "drives", "drive_a", "can.csv")
    ap.add_argument("--dbc", default=dbc)
    ap.add_argument("--log", default=log)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    pin = ["taskset", "-c", "0"] if subprocess.run(["which", "taskset"], capture_output=True).returncode == 0 else []
    subprocess.run(["cargo", "build", "--release", "--locked", "-q"], cwd=ROOT, check=True)
    exe = os.path.join(ROOT, "target", "release", "dashflow")
    out = subprocess.run(pin + [exe, "bench-decode", "--repeat", str(a.repeat), "--dbc", a.dbc, a.log],
                         capture_output=True, text=True, check=True).stdout
    kv = dict(x.split("=") for x in out.split())
    ours_s, ours_values = float(kv["seconds"]), int(kv["values"])
    if pin:
        os.sched_setaffinity(0, {0})
    best = best_dec = None
    for _ in range(max(1, a.repeat // 2)):
        lines, values, s, d = cantools_decode(a.dbc, a.log)
        best = s if best is None else min(best, s)
        best_dec = d if best_dec is None else min(best_dec, d)
    if values != ours_values:
        print(f"warning: cantools decoded {values} values, dashflow {ours_values}", file=sys.stderr)
    ours_dec = float(kv["decode_seconds"])
    print(f"log: {a.log} ({lines} frames, {values} signal values)")
    print("                    read + decode            decode step only")
    print(f"cantools: {lines / best:14.0f} frames/s ({best:.3f} s) {lines / best_dec:14.0f} frames/s ({best_dec:.3f} s)")
    print(f"dashflow: {lines / ours_s:14.0f} frames/s ({ours_s:.4f} s){lines / ours_dec:14.0f} frames/s ({ours_dec:.4f} s)")
    print(f"ratio:    {best / ours_s:14.1f}x                 {best_dec / ours_dec:14.1f}x   (target 100x)")


if __name__ == "__main__":
    main()
