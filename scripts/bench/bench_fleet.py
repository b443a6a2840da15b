#!/usr/bin/env python3
"""Fleet throughput: `dashflow run` of a frames pipeline against ffmpeg on the same files.

usage: scripts/bench/bench_fleet.py [--minutes 8,1,3,5,2,7,1,4,6,3] [--workers 2] [--fleet synth|x264|both] [--repeat N]

Two fleets of drives of uneven length (one drive per entry of --minutes, one-minute files),
made once under target/bench-fleet:
  synth  `dashflow synth` drives: 1280x720 30 fps openh264 H.264 (rendered road scenes);
  x264   the same drive lengths of natural content: the shared highway clip
         (../shared/data/video) looped and scaled to 1280x720 30 fps, x264 at 8 Mbit/s with
         B-frames (what dashcams record).
For each fleet it runs
  dashflow run  (video_decode 256 x 256 at 5 fps, default `threads: auto`, into a Parquet
                frames table) with --workers W, and with --workers 1 --cores 1 pinned to one
                CPU with taskset (scaling);
  ffmpeg        -threads 1 -i FILE -vf fps=5,scale=256:256 -pix_fmt rgb24 -f null -, one
                single-threaded process per core over all the fleet's files (a pool of W);
and prints wall times, frames per second, the ratio ffmpeg wall / dashflow wall (goal: 1.0 or
better) and the speed-up of W workers over 1 (goal: at least 1.8 for 2).
"""
import argparse, concurrent.futures, glob, json, os, resource, shutil, subprocess, sys, time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# DASHFLOW_EXE: another build to measure (an A/B against an older commit); default the release build.
EXE = os.environ.get("DASHFLOW_EXE") or os.path.join(ROOT, "target", "release", "dashflow")
CACHE = os.path.join(ROOT, "target", "bench-fleet")
SHARED = os.environ.get("DASHFLOW_DATA", os.path.join(ROOT, "..", "shared", "data"))


def sh(cmd, **kw):
    return subprocess.run(cmd, check=True, capture_output=True, text=True, **kw)


def child_cpu():
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed(f):
    """(wall s, CPU s of the processes it ran, result)."""
    c0, t0 = child_cpu(), time.perf_counter()
    res = f()
    return time.perf_counter() - t0, child_cpu() - c0, res


def synth_fleet(minutes):
    out = os.path.join(CACHE, "synth-" + "-".join(map(str, minutes)))
    if os.path.isdir(out):
        return out
    tmp = out + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    for i, m in enumerate(minutes):
        part = os.path.join(tmp, f"part{i}")
        sh([EXE, "synth", part, "--drives", "1", "--minutes", str(m), "--seed", str(100 + i)])
        (drive,) = [d for d in os.listdir(part) if os.path.isdir(os.path.join(part, d))]
        os.rename(os.path.join(part, drive), os.path.join(tmp, f"drive_{i:02d}_{m}min"))
        shutil.rmtree(part)
    os.rename(tmp, out)
    return out


def x264_minute(bframes=True):
    """The shared highway clip as one minute of 720p30 x264 at 8 Mbit/s, with B-frames (-bf 3)
    or P pictures only (-bf 0), made once."""
    name = "highway_720p30_x264_8M_60s.mp4" if bframes else "highway_720p30_x264_8M_60s_bf0.mp4"
    minute = os.path.join(CACHE, name)
    if os.path.exists(minute):
        return minute
    src = os.path.join(SHARED, "video", "highway_960x540_25fps_audio-first.mp4")
    if not os.path.exists(src):
        sys.exit(f"no shared highway clip at {src} (set DASHFLOW_DATA)")
    os.makedirs(CACHE, exist_ok=True)
    sh(["ffmpeg", "-v", "error", "-y", "-stream_loop", "-1", "-i", src, "-t", "60", "-an",
        "-vf", "scale=1280:720,fps=30", "-c:v", "libx264", "-preset", "veryfast", "-b:v", "8M",
        "-maxrate", "8M", "-bufsize", "16M", "-bf", "3" if bframes else "0", "-g", "60", minute + ".tmp.mp4"])
    os.rename(minute + ".tmp.mp4", minute)
    return minute


def x264_fleet(minutes):
    out = os.path.join(CACHE, "x264-" + "-".join(map(str, minutes)))
    if os.path.isdir(out):
        return out
    minute = x264_minute()
    tmp = out + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    for i, m in enumerate(minutes):
        d = os.path.join(tmp, f"drive_{i:02d}_{m}min")
        os.makedirs(d)
        for k in range(m):
            # One-minute files named by their start, as a dashcam writes them.
            os.link(minute, os.path.join(d, f"front_2020-02-03_{10 + i:02d}-{k:02d}-00.mp4"))
    os.rename(tmp, out)
    return out


def files_of(fleet):
    return sorted(glob.glob(os.path.join(fleet, "*", "*.mp4")))


def run_dashflow(fleet, workers, out, extra=(), pin=None):
    """(wall, cpu, frames, issues) of a run; `pin`: the CPU list it runs on (taskset)."""
    shutil.rmtree(out, ignore_errors=True)
    p = os.path.join(os.path.dirname(out), "fleet.yaml")
    open(p, "w").write(f"drives:\n  path: {fleet}\n  can: []\noutput:\n  path: {out}\nstages:\n"
                       "  - id: frames\n    type: video_decode\n    fps: 5\n    width: 256\n    height: 256\n"
                       "  - id: sink\n    type: parquet_sink\n    table: video_frames\n")
    cmd = [EXE, "run", p, "--workers", str(workers), *extra]
    if pin is not None and shutil.which("taskset"):
        cmd = ["taskset", "-c", pin, *cmd]
    wall, cpu, _ = timed(lambda: sh(cmd))
    s = json.load(open(os.path.join(out, "_dashflow_summary.json")))
    return wall, cpu, s["rows"].get("video_frames", 0), len(s["issues"])


def run_ffmpeg(files, procs):
    def one(f):
        sh(["ffmpeg", "-v", "error", "-threads", "1", "-filter_threads", "1", "-i", f,
            "-vf", "fps=5,scale=256:256", "-pix_fmt", "rgb24", "-f", "null", "-"])
    def pool():
        with concurrent.futures.ThreadPoolExecutor(procs) as p:
            list(p.map(one, files))
    wall, cpu, _ = timed(pool)
    return wall, cpu


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", default="8,1,3,5,2,7,1,4,6,3")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--fleet", default="both", choices=["synth", "x264", "both"])
    ap.add_argument("--repeat", type=int, default=1, help="interleaved rounds; the fastest run of each is printed")
    a = ap.parse_args()
    minutes = [int(m) for m in a.minutes.split(",")]
    sh(["cargo", "build", "--release", "--locked", "-q"], cwd=ROOT)
    kinds = ["synth", "x264"] if a.fleet == "both" else [a.fleet]
    work = os.path.join(CACHE, "runs")
    os.makedirs(work, exist_ok=True)
    print(f"{len(minutes)} drives of {a.minutes} minutes (720p 30 fps, one-minute files), "
          f"{a.workers} workers / {a.workers} ffmpeg processes, {os.cpu_count()} cores")
    for kind in kinds:
        fleet = synth_fleet(minutes) if kind == "synth" else x264_fleet(minutes)
        files = files_of(fleet)
        out = os.path.join(work, "out")
        # Interleaved rounds, each configuration's fastest kept: the machine's speed drifts by
        # more than the differences measured (a shared 2-core VM: ±15 % from run to run).
        best = {}
        for _ in range(a.repeat):
            runs = {
                "ffmpeg": lambda: (*run_ffmpeg(files, a.workers), None, None),
                "dashflow": lambda: run_dashflow(fleet, a.workers, out),
                # Scaling by workers: one worker on one core (single-threaded decoding, and
                # GStreamer's and the sink's threads on that core too), against W workers on
                # W cores.
                "one": lambda: run_dashflow(fleet, 1, out, ["--cores", "1"], pin="0"),
            }
            for k, f in runs.items():
                r = f()
                if k not in best or r[0] < best[k][0]:
                    best[k] = r
        (ff, ffc, _, _), (dw, dwc, frames, issues), (d1, d1c, frames1, _) = best["ffmpeg"], best["dashflow"], best["one"]
        assert frames == frames1, (frames, frames1)
        rounds = f", fastest of {a.repeat} interleaved rounds" if a.repeat > 1 else ""
        print(f"{kind}: {len(files)} files, {frames} frames out ({issues} issues){rounds}\n"
              f"  ffmpeg x{a.workers}:          wall {ff:7.1f} s  cpu {ffc:7.1f} s  {frames / ff:7.1f} frames/s\n"
              f"  dashflow {a.workers} workers:    wall {dw:7.1f} s  cpu {dwc:7.1f} s  {frames / dw:7.1f} frames/s  "
              f"ratio {ff / dw:.2f} (ffmpeg wall / dashflow wall), cpu ratio {ffc / dwc:.2f}\n"
              f"  dashflow 1 worker, 1 core: wall {d1:7.1f} s  cpu {d1c:7.1f} s  {frames / d1:7.1f} frames/s  "
              f"{a.workers} workers / 1: {d1 / dw:.2f}x", flush=True)

if __name__ == "__main__":
    main()
