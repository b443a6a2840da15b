#!/usr/bin/env python3
"""How long `dashflow synth` takes to generate a drive: video (rendered and encoded as H.264 MP4)
plus CAN logs and ground truth.

usage: scripts/bench/bench_synth.py [--minutes 60] [--width 1280 --height 720 --fps 30] [--threads 0]
Builds the release binary if needed, generates one drive of the given length into a temporary
folder, and prints the wall time, the CPU time, the frames per second and the speed against
real time. The target of issue 4: an hour of 720p in a few minutes on 2 cores.
"""
import argparse, json, os, re, subprocess, tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=60)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--fps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args()
    subprocess.run(["cargo", "build", "--release", "--locked", "-q"], cwd=ROOT, check=True)
    exe = os.path.join(ROOT, "target", "release", "dashflow")
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "drives")
        cmd = ["/usr/bin/time", "-f", "TIME %e %U %S %M", exe, "synth", out, "--drives", "1",
               "--minutes", str(a.minutes), "--width", str(a.width), "--height", str(a.height),
               "--fps", str(a.fps), "--threads", str(a.threads)]
        r = subprocess.run(cmd, capture_output=True, text=True, check=True)
        wall, user, sys_, kb = re.search(r"TIME (\S+) (\S+) (\S+) (\d+)", r.stderr).groups()
        meta = json.load(open(os.path.join(out, "drive_000", "synth.json")))
        frames = meta["video"]["frames"]
        size = sum(os.path.getsize(os.path.join(out, "drive_000", f["file"])) for f in meta["video"]["files"])
        wall, cpu = float(wall), float(user) + float(sys_)
        print(f"{a.minutes:g} min of {a.width}x{a.height} at {a.fps} fps ({frames} frames, "
              f"{len(meta['video']['files'])} files, {size / 2**20:.0f} MiB) on {os.cpu_count()} cores:")
        print(f"  wall {wall:.1f} s, cpu {cpu:.1f} s, {frames / wall:.0f} frames/s, "
              f"{a.minutes * 60 / wall:.1f}x real time, peak RSS {int(kb) / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
