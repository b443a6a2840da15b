#!/usr/bin/env python3
"""The default event rules (pipelines/events.yaml) beside the first rule set
(pipelines/events_v1.yaml) on one generated fleet of highway and urban drives.

usage: scripts/compare/compare_event_rules.py [--drives 12] [--minutes 4] [--seed 29] [--no-faults]
                                      [--out target/event-rules] [--dashflow target/release/dashflow]

Makes the fleet with `dashflow synth --script mixed --no-video` (faults on: malformed CAN lines,
logger dropouts, the last log cut by a power cut), runs both pipelines on it, and prints:
  - per event type, reference, found, precision, recall and matches with start and end within
    0.5 s of each rule set (dashflow's own evaluation, event_matches/_report.json);
  - per negative manoeuvre (S-bends, parking, creeping: no event of the rules), how many had an
    event found on them;
  - tests/py/check_events.py's independent count of spurious events, events on negatives and
    overlapping events of one exclusive group (turns and lane changes to either side).
"""
import argparse, json, os, subprocess, sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def run(cmd, **kw):
    return subprocess.run(cmd, check=True, capture_output=True, text=True, **kw).stdout


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drives", type=int, default=12)
    ap.add_argument("--minutes", type=float, default=4.0)
    ap.add_argument("--seed", type=int, default=29)
    ap.add_argument("--no-faults", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "target" / "event-rules"))
    ap.add_argument("--dashflow", default=str(ROOT / "target" / "release" / "dashflow"))
    a = ap.parse_args()
    out = Path(a.out)
    drives = out / "drives"
    if drives.exists():
        run(["rm", "-rf", str(drives)])
    synth = [a.dashflow, "synth", str(drives), "--no-video", "--script", "mixed", "--drives", str(a.drives),
             "--minutes", str(a.minutes), "--seed", str(a.seed)] + ([] if a.no_faults else ["--faults"])
    run(synth)
    reports, checks = {}, {}
    for rules in ["events_v1", "events"]:
        dest = out / rules
        if dest.exists():
            run(["rm", "-rf", str(dest)])  # not an incremental run over another binary's output
        env = dict(os.environ, DASHFLOW_SYNTH=str(drives), DASHFLOW_OUT=str(dest))
        run([a.dashflow, "run", str(ROOT / "pipelines" / f"{rules}.yaml")], env=env)
        reports[rules] = json.loads((dest / "event_matches" / "_report.json").read_text())
        text = run([sys.executable, str(ROOT / "tests/py/check_events.py"), str(dest), str(drives), "--allow-problems"])
        checks[rules] = next(l for l in text.splitlines() if l.startswith("problems:"))
    print(f"{a.drives} drives of {a.minutes} min (seed {a.seed}, mixed highway and urban, "
          f"{'no faults' if a.no_faults else 'faults'})\n")
    print("| Event | Reference | Found (first / default) | Precision (first / default) | Recall (first / default) | On time, 0.5 s (first / default) |")
    print("|---|---|---|---|---|---|")
    rows = {r: {e["event"]: e for e in reports[r]["events"]} for r in reports}
    f = lambda x: "–" if x is None else f"{x:.3f}"
    for ev in sorted(set(rows["events"]) | set(rows["events_v1"])):
        o, n = rows["events_v1"].get(ev, {}), rows["events"].get(ev, {})
        print(f"| {ev} | {n.get('reference_events', o.get('reference_events'))} | {o.get('found_events')} / {n.get('found_events')} "
              f"| {f(o.get('precision'))} / {f(n.get('precision'))} | {f(o.get('recall'))} / {f(n.get('recall'))} "
              f"| {o.get('on_time')} / {n.get('on_time')} |")
    print("\n| Negative | Scripted | With an event (first / default) | Events on them (first / default) |")
    print("|---|---|---|---|")
    neg = {r: {e["manoeuvre"]: e for e in reports[r]["negatives"]} for r in reports}
    on = lambda e: ", ".join(f"{k} {v}" for k, v in e.get("events_on_them", {}).items()) or "–"
    for m in sorted(neg["events"]):
        o, n = neg["events_v1"].get(m, {}), neg["events"][m]
        print(f"| {m} | {n['scripted']} | {o.get('with_an_event')} / {n['with_an_event']} | {on(o)} / {on(n)} |")
    print("\ntests/py/check_events.py:")
    for r in ["events_v1", "events"]:
        print(f"  {r + '.yaml:':<16} {checks[r]}")


if __name__ == "__main__":
    main()
