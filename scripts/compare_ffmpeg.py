#!/usr/bin/env python3
"""Compare dashflow's video decoding with ffmpeg on the same files and thread count.

usage: scripts/compare_ffmpeg.py [--threads T] [--seconds S] [FILE ...]
Without files, makes 720p and 1080p H.264 clips (S seconds, 25 fps, GStreamer's openh264enc,
moving test pattern) under target/bench-videos. For each file, runs
  ffmpeg -threads T -i IN -vf fps=5,scale=256:256 -pix_fmt rgb24 -f null -
and `dashflow bench-video IN --threads T` (decode to 256 x 256 RGB at 5 fps, frames handed to
the caller), best of 3 each, and prints output frames per second and the ratio dashflow/ffmpeg
(target: 1.0 or better).
"""
import argparse, os, re, subprocess, time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def make(path, w, h, seconds):
    if os.path.exists(path):
        return
    os.makedirs(os.path.dirname(path), exist_ok=True)
    desc = (f"videotestsrc num-buffers={seconds * 25} pattern=ball ! video/x-raw,width={w},height={h},framerate=25/1 "
            f"! videoconvert ! openh264enc bitrate={w * h * 4} ! h264parse ! mp4mux ! filesink location={path}")
    subprocess.run(["gst-launch-1.0", "-q"] + desc.split(" "), check=True, stderr=subprocess.DEVNULL)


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
        d = os.path.join(ROOT, "target", "bench-videos")
        files = [os.path.join(d, f"h264_720p_{a.seconds}s.mp4"), os.path.join(d, f"h264_1080p_{a.seconds}s.mp4")]
        make(files[0], 1280, 720, a.seconds)
        make(files[1], 1920, 1080, a.seconds)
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
