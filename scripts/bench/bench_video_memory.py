#!/usr/bin/env python3
"""Peak memory of `dashflow run` decoding 720p video into the frames table: flat in drive
length and in the number of drives.

usage: scripts/bench/bench_video_memory.py [--workers 2] [--threads auto] [--short 60] [--long 600] [--drives 10]

The video is random noise (x264 at 20 Mbit/s of /dev/urandom frames, 1280x720 30 fps), so the
256 x 256 frames written are close to incompressible: zstd cannot shrink the pixel column, and
the Parquet writer's buffers are as large as they get. Made once under target/bench-videos:
one file of --short seconds, and one of --long seconds (the short one repeated, stream copy).
Runs a pipeline decoding into the frames table with --workers, for
  1 drive of --short s,  1 drive of --long s,  --drives drives of --short s,
and prints each run's peak resident memory (from /usr/bin/time) and the ratios long/short and
many/one (target: within 1.20: memory must not grow with drive length or fleet size), with the
written table's bytes per raw pixel byte (near 1.0: nothing to compress).
"""
import argparse, os, re, shutil, subprocess, tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CACHE = os.path.join(ROOT, "target", "bench-videos")
# DASHFLOW_EXE: another build to measure (an A/B against an older commit); default the release build.
EXE = os.environ.get("DASHFLOW_EXE") or os.path.join(ROOT, "target", "release", "dashflow")


def noise_video(seconds, short):
    os.makedirs(CACHE, exist_ok=True)
    base = os.path.join(CACHE, f"noise_720p30_{short}s.mp4")
    if not os.path.exists(base):
        subprocess.run(["ffmpeg", "-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "yuv420p", "-s", "1280x720",
                        "-r", "30", "-t", str(short), "-i", "/dev/urandom", "-c:v", "libx264", "-preset", "ultrafast",
                        "-b:v", "20M", "-maxrate", "20M", "-bufsize", "40M", "-g", "60", base], check=True)
    if seconds == short:
        return base
    out = os.path.join(CACHE, f"noise_720p30_{seconds}s.mp4")
    if not os.path.exists(out):
        lst = out + ".txt"
        open(lst, "w").write("".join(f"file '{base}'\n" for _ in range(seconds // short)))
        subprocess.run(["ffmpeg", "-v", "error", "-y", "-f", "concat", "-safe", "0", "-i", lst, "-c", "copy", out], check=True)
        os.remove(lst)
    return out


def cut_video(seconds, short):
    """A --seconds noise file with its index first (faststart), cut at 90 % as a power loss
    cuts a recording: its frames decode up to the cut, then it ends in a fault, and the sink
    flags the frames already written."""
    out = os.path.join(CACHE, f"noise_720p30_{seconds}s_cut90.mp4")
    if not os.path.exists(out):
        full = out + ".full.mp4"
        subprocess.run(["ffmpeg", "-v", "error", "-y", "-i", noise_video(seconds, short), "-c", "copy",
                        "-movflags", "+faststart", full], check=True)
        data = open(full, "rb").read()
        open(out, "wb").write(data[: len(data) * 9 // 10])
        os.remove(full)
    return out


def peak(videos, drives_n, tmp, workers, threads):
    """Peak RSS (MiB) of a run over `drives_n` drives, each holding `videos`."""
    if isinstance(videos, str):
        videos = [videos]
    drives = os.path.join(tmp, "drives")
    shutil.rmtree(drives, ignore_errors=True)
    for i in range(drives_n):
        d = os.path.join(drives, f"d{i:02d}")
        os.makedirs(d)
        for k, v in enumerate(videos):
            os.symlink(v, os.path.join(d, f"front_2020-02-03_10-{k * 10:02d}-00.mp4"))
    out = os.path.join(tmp, "out")
    shutil.rmtree(out, ignore_errors=True)
    p = os.path.join(tmp, "p.yaml")
    open(p, "w").write(f"drives:\n  path: {drives}\n  can: []\noutput:\n  path: {out}\nstages:\n"
                       f"  - id: frames\n    type: video_decode\n    threads: {threads}\n"
                       "  - id: sink\n    type: parquet_sink\n    table: video_frames\n")
    r = subprocess.run(["/usr/bin/time", "-v", EXE, "run", p,
                        "--workers", str(workers)], capture_output=True, text=True, check=True)
    kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", r.stderr).group(1))
    frames = int(re.search(r"video_frames: (\d+)", r.stdout).group(1))
    size = sum(os.path.getsize(os.path.join(dp, f)) for dp, _, fs in os.walk(os.path.join(out, "video_frames")) for f in fs)
    return kb / 1024, size / max(1, frames * 256 * 256 * 3)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", default="auto", help="video_decode threads: auto, 1, 2, ...")
    ap.add_argument("--short", type=int, default=60)
    ap.add_argument("--long", type=int, default=600)
    ap.add_argument("--drives", type=int, default=10)
    ap.add_argument("--cut", type=int, default=0,
                    help="instead: a drive of one N-second file cut at 90 %%, then with a second whole file")
    a = ap.parse_args()
    subprocess.run(["cargo", "build", "--release", "--locked", "-q"], cwd=ROOT, check=True)
    if a.cut:
        cut, whole = cut_video(a.cut, a.short), noise_video(a.cut, a.short)
        with tempfile.TemporaryDirectory(dir=os.path.join(ROOT, "target")) as tmp:
            w, _ = peak(whole, 1, tmp, a.workers, a.threads)
            c, _ = peak(cut, 1, tmp, a.workers, a.threads)
            cw, _ = peak([cut, whole], 1, tmp, a.workers, a.threads)
        print(f"peak RSS, {a.cut} s 720p noise: whole {w:.1f} MiB; cut at 90 % {c:.1f} MiB; "
              f"cut + a whole second file {cw:.1f} MiB")
        return
    short, long_ = noise_video(a.short, a.short), noise_video(a.long, a.short)
    with tempfile.TemporaryDirectory(dir=os.path.join(ROOT, "target")) as tmp:
        one, c1 = peak(short, 1, tmp, a.workers, a.threads)
        longer, c2 = peak(long_, 1, tmp, a.workers, a.threads)
        many, c3 = peak(short, a.drives, tmp, a.workers, a.threads)
    print(f"720p noise, {a.workers} workers, threads {a.threads}; written bytes per raw pixel byte "
          f"{c1:.3f} / {c2:.3f} / {c3:.3f}")
    print(f"  peak RSS: 1 drive of {a.short} s: {one:.1f} MiB, 1 drive of {a.long} s: {longer:.1f} MiB "
          f"(ratio {longer / one:.2f}), {a.drives} drives of {a.short} s: {many:.1f} MiB (ratio {many / one:.2f}); "
          "target <= 1.20")


if __name__ == "__main__":
    main()
