#!/usr/bin/env python3
"""dashflow's video stage and dataset pipeline against ffmpeg, side by side, on three fleets.

usage: scripts/compare/compare_ffmpeg_fleets.py [--minutes 3,2] [--workers 2] [--rounds 3] [--fleets x264-b,x264-p,synth]

Three fleets of the same drives (one per entry of --minutes, in one-minute 1280x720 30 fps
files, with the CAN logs and camera offsets of `dashflow synth`), made once under
target/bench-fleet:
  x264-b  every video the shared highway clip (../shared/data/video) looped and scaled, x264 at
          8 Mbit/s with B-frames (-bf 3, x264's B-pyramid): natural content at a dashcam's bitrate;
  x264-p  the same with P pictures only (-bf 0), as most dashcams record;
  synth   the generated drives' own videos (openh264: every picture a reference).
Each round runs, for every fleet, one after the other:
  ffmpeg    as a user runs it: one process per drive (its files joined by the concat demuxer),
            -threads 1 -vf fps=5,scale=256:256 -pix_fmt rgb24 -f null -, as many at once as
            there are workers;
  video     `dashflow run` of video_decode (256 x 256 at 5 fps) into a Parquet frames table;
  dataset   pipelines/dataset.yaml's stages (CAN, video, align, split, clip, augment, sinks);
and on the synth fleet also
  auto      the dataset with `offset: auto` instead of the offsets of synth.json;
  lerobot   the dataset with a `lerobot_export` stage.
It prints, per fleet, each run's wall time and CPU time (the best of the interleaved rounds)
and the ratios the goals are stated in: ffmpeg wall / video wall (goal >= 1.3 on x264-b,
>= 1.0 on x264-p and synth), dataset / video (<= 1.10 on synth), auto / dataset (<= 1.05),
lerobot / dataset (<= 1.30).
"""
import argparse, concurrent.futures, os, sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench"))
import bench_fleet as bf  # noqa: E402
import bench_dataset as bd  # noqa: E402

CACHE = bf.CACHE


def fleet(kind, minutes):
    """A fleet directory of `kind` over the generated drives of `minutes`."""
    if kind == "synth":
        return bf.synth_fleet(minutes)
    return bd.with_video(minutes, bf.x264_minute(kind == "x264-b"), f"{kind}-can")


def run_ffmpeg(path, procs):
    """One ffmpeg process per drive over its files in order, `procs` at once: (wall, cpu)."""
    lists = []
    for d in sorted(os.listdir(path)):
        files = sorted(f for f in os.listdir(os.path.join(path, d)) if f.endswith(".mp4"))
        if files:
            lst = os.path.join(CACHE, f"concat-{os.path.basename(path)}-{d}.txt")
            open(lst, "w").write("".join(f"file '{os.path.join(path, d, f)}'\n" for f in files))
            lists.append(lst)

    def one(lst):
        bf.sh(["ffmpeg", "-v", "error", "-threads", "1", "-filter_threads", "1", "-f", "concat", "-safe", "0",
               "-i", lst, "-vf", "fps=5,scale=256:256", "-pix_fmt", "rgb24", "-f", "null", "-"])

    def pool():
        with concurrent.futures.ThreadPoolExecutor(procs) as p:
            list(p.map(one, lists))
    wall, cpu, _ = bf.timed(pool)
    return wall, cpu, None


def run_dashflow(path, body, workers, work):
    """(wall, cpu, summary) of `dashflow run` of `body` over the fleet at `path`."""
    c0 = bf.child_cpu()
    wall, summary, _ = bd.run(path, body, workers, work)
    return wall, bf.child_cpu() - c0, summary


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", default="3,2")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--fleets", default="x264-b,x264-p,synth")
    a = ap.parse_args()
    minutes = [int(m) for m in a.minutes.split(",")]
    bf.sh(["cargo", "build", "--release", "--locked", "-q"], cwd=bf.ROOT)
    work = os.path.join(CACHE, "compare-runs")
    os.makedirs(work, exist_ok=True)
    kinds = a.fleets.split(",")
    paths = {k: fleet(k, minutes) for k in kinds}
    dataset = bd.stages(True)
    runs = {
        "ffmpeg": None,
        "video": bd.VIDEO_ONLY,
        "dataset": dataset,
        "auto": dataset.replace("    offset_file: synth.json\n", "    offset: auto\n"),
        "lerobot": dataset + "  - id: lerobot\n    type: lerobot_export\n    input: augment.frames\n",
    }
    assert "offset: auto" in runs["auto"]
    print(f"{len(minutes)} drives of {a.minutes} minutes (720p 30 fps, one-minute files), {a.workers} workers / "
          f"{a.workers} ffmpeg processes at once, {os.cpu_count()} cores; best of {a.rounds} interleaved rounds",
          flush=True)
    best = {}
    for r in range(a.rounds):
        for kind in kinds:
            for name, body in runs.items():
                if name in ("auto", "lerobot") and kind != "synth":
                    continue
                if body is None:
                    res = run_ffmpeg(paths[kind], a.workers)
                else:
                    res = run_dashflow(paths[kind], body, a.workers, work)
                key = (kind, name)
                if key not in best or res[0] < best[key][0]:
                    best[key] = res
                print(f"  round {r + 1} {kind:7s} {name:8s} wall {res[0]:6.1f} s  cpu {res[1]:6.1f} s", flush=True)
    for kind in kinds:
        got = {name: best[(kind, name)] for name in runs if (kind, name) in best}
        frames = got["video"][2]["rows"].get("video_frames", 0)
        print(f"{kind}: {frames} frames out")
        for name, (wall, cpu, _) in got.items():
            print(f"  {name:8s} wall {wall:6.1f} s  cpu {cpu:6.1f} s")
        ff, v, d = got["ffmpeg"][0], got["video"][0], got["dataset"][0]
        goal = 1.3 if kind == "x264-b" else 1.0
        line = f"  ffmpeg / video {ff / v:.2f} (goal >= {goal}), cpu {got['ffmpeg'][1] / got['video'][1]:.2f}; dataset / video {d / v:.2f}"
        if "auto" in got:
            line += f" (goal <= 1.10); auto / dataset {got['auto'][0] / d:.3f} (goal <= 1.05); " \
                    f"lerobot / dataset {got['lerobot'][0] / d:.2f} (goal <= 1.30)"
        print(line, flush=True)


if __name__ == "__main__":
    main()
