#!/usr/bin/env python3
"""Peak memory of `dashflow run` decoding a 1-minute and a 10-minute 720p video.

usage: scripts/bench_video_memory.py [--short S] [--long L] [--threads T]
Makes the two H.264 files (GStreamer's openh264enc) under target/bench-videos, runs a pipeline
that decodes each into the frames table, and reports each run's peak resident memory (from
/usr/bin/time) and the ratio long/short (target: within 1.2, memory must not grow with length).
"""
import argparse, os, re, subprocess, tempfile

import bench_videos

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def peak_kb(video, tmp, threads):
    drives = os.path.join(tmp, "drives-" + os.path.basename(video))
    os.makedirs(os.path.join(drives, "d"), exist_ok=True)
    link = os.path.join(drives, "d", os.path.basename(video))
    if not os.path.exists(link):
        os.symlink(video, link)
    p = os.path.join(tmp, "p.yaml")
    open(p, "w").write(f"drives:\n  path: {drives}\n  can: []\noutput:\n  path: {tmp}/out\nstages:\n"
                       f"  - id: frames\n    type: video_decode\n    threads: {threads}\n  - id: sink\n    type: parquet_sink\n    table: video_frames\n")
    r = subprocess.run(["/usr/bin/time", "-v", os.path.join(ROOT, "target", "release", "dashflow"), "run", p, "--workers", "1"],
                       capture_output=True, text=True, check=True)
    return int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", r.stderr).group(1))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--short", type=int, default=60)
    ap.add_argument("--long", type=int, default=600)
    ap.add_argument("--threads", type=int, default=0, help="decoder threads (2+: parallel chunks)")
    a = ap.parse_args()
    short, long_ = bench_videos.path(1280, 720, a.short), bench_videos.path(1280, 720, a.long)
    subprocess.run(["cargo", "build", "--release", "--locked", "-q"], cwd=ROOT, check=True)
    with tempfile.TemporaryDirectory() as tmp:
        s, l = peak_kb(short, tmp, a.threads), peak_kb(long_, tmp, a.threads)
    print(f"threads {a.threads}: peak RSS: {a.short} s: {s / 1024:.1f} MiB, {a.long} s: {l / 1024:.1f} MiB, ratio {l / s:.2f} (target <= 1.20)")


if __name__ == "__main__":
    main()
