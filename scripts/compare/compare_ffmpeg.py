#!/usr/bin/env python3
"""Compare dashflow's video decoding with ffmpeg on the same files and thread count.

usage: scripts/compare/compare_ffmpeg.py [--threads T] [--seconds S] [FILE ...]
Without files, makes 720p and 1080p H.264 clips (S seconds, 25 fps, GStreamer's openh264enc,
moving test pattern) under target/bench-videos. For each file, runs
  ffmpeg -threads T -i IN -vf fps=5,scale=256:256 -pix_fmt rgb24 -f null -
and `dashflow bench-video IN --threads T` (decode to 256 x 256 RGB at 5 fps, frames handed to
the caller), best of 3 each, and prints output frames per second and the ratio dashflow/ffmpeg
(target: 1.0 or better).
"""
import argparse, os, re, subprocess, sys, time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench"))
import bench_videos  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def best(cmd, n=3):
    out, t = None, None
    for _ in range(n):
        t0 = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, check=True)
        dt = time.perf_counter() - t0
        if t is None or dt < t:
            t, out = dt, r.stdout + r.stderr
    return t, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--seconds", type=int, default=30)
    ap.add_argument("files", nargs="*")
    a = ap.parse_args()
    files = a.files
    if not files:
        files = [bench_videos.path(1280, 720, a.seconds), bench_videos.path(1920, 1080, a.seconds)]
    subprocess.run(["cargo", "build", "--release", "--locked", "-q"], cwd=ROOT, check=True)
    exe = os.path.join(ROOT, "target", "release", "dashflow")
    print(f"threads: {a.threads}")
    for f in files:
        ft, _ = best(["ffmpeg", "-v", "error", "-threads", str(a.threads), "-i", f, "-vf", "fps=5,scale=256:256",
                      "-pix_fmt", "rgb24", "-f", "null", "-"])
        dt, out = best([exe, "bench-video", f, "--threads", str(a.threads)])
        frames = int(re.search(r"frames=(\d+)", out).group(1))
        print(f"{os.path.basename(f)}: {frames} frames; ffmpeg {frames / ft:7.1f} frames/s ({ft:.2f} s); "
              f"dashflow {frames / dt:7.1f} frames/s ({dt:.2f} s); ratio {ft / dt:.2f}")


if __name__ == "__main__":
    main()
