#!/usr/bin/env python3
"""Dataset pipeline throughput and memory: hours of drive per hour of wall time.

usage: scripts/bench/bench_dataset.py [--fleet synth|x264|both] [--workers 2] [--repeat N] [--memory] [--no-throughput]

Fleets (made once under target/bench-fleet by scripts/bench/bench_fleet.py's helpers; 10 drives of
8, 1, 3, 5, 2, 7, 1, 4, 6 and 3 minutes = 40 min of 1280x720 30 fps in one-minute files):
  synth  `dashflow synth` drives (openh264, rendered road scenes) with their CAN logs;
  x264   the same drives' CAN logs and camera offsets, with every video file replaced by the
         shared highway clip looped and scaled to 720p 30 fps, x264 at 8 Mbit/s with B-frames
         (natural content at a dashcam's bitrate; the labels do not match the pictures, the
         work per frame is what counts).
For each fleet it runs, on W workers:
  video alone    video_decode (256 x 256, 5 fps) into a Parquet frames table;
  dataset        pipelines/dataset.yaml's stages: CAN read and decode, video_decode, align,
                 split, clip (40 s), augment (flip + reverse on train), the frames, clips and
                 coverage tables;
  dataset, no augmentation   the same without the augment stage (its copies are extra rows to
                 write: 3x the pixels of every training clip);
  dataset + LeRobot export   the dataset with a `lerobot_export` stage (every clip encoded to
                 H.264 once more);
  dataset, offset: auto      the dataset with each drive's camera offset estimated from its
                 frames and CAN (frames held on disk until the drive's end) instead of read
                 from synth.json;
and prints hours of drive per hour of wall time (goal: 27x, the paper's 18 h in 40 min) and the
dataset's wall over the video stage's (goal: within 10 %).
--memory: peak RSS of the dataset pipeline on one generated 5-minute drive and one 30-minute
drive (goal: within 20 %).
"""
import argparse, json, os, re, shutil, subprocess, sys, time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_fleet as bf  # noqa: E402

ROOT = bf.ROOT
EXE = bf.EXE
DBC = os.path.join(ROOT, "pipelines", "demo", "dashflow_demo.dbc")
MINUTES = [8, 1, 3, 5, 2, 7, 1, 4, 6, 3]


def x264_dataset_fleet(minutes):
    """The synth fleet's drives (CAN logs, synth.json) with x264 video under the same names."""
    return with_video(minutes, bf.x264_minute(), "x264can")


def with_video(minutes, minute, name):
    """The synth fleet's drives of `minutes` with every video file replaced by `minute` (a
    hard link), made once under `name`."""
    synth = bf.synth_fleet(minutes)
    out = os.path.join(bf.CACHE, f"{name}-" + "-".join(map(str, minutes)))
    if os.path.isdir(out):
        return out
    tmp = out + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    for d in sorted(os.listdir(synth)):
        os.makedirs(os.path.join(tmp, d))
        for f in os.listdir(os.path.join(synth, d)):
            src = minute if f.endswith(".mp4") else os.path.join(synth, d, f)
            os.link(src, os.path.join(tmp, d, f))
    os.rename(tmp, out)
    return out


def stages(augment):
    shipped = open(os.path.join(ROOT, "pipelines", "dataset.yaml")).read()
    text = shipped[shipped.index("stages:"):].replace("${DASHFLOW_SYNTH:-../out/synth}/dashflow_synth.dbc", DBC)
    if not augment:
        # Without the augment stage the sinks read the clip stage.
        text = re.sub(r"  - id: augment\n(    .*\n)+", "", text)
        text = text.replace("input: augment.frames", "input: clip.frames").replace("input: augment.clips", "input: clip.clips")
    return text


VIDEO_ONLY = ("stages:\n  - id: frames\n    type: video_decode\n    fps: 5\n    width: 256\n    height: 256\n"
              "  - id: sink\n    type: parquet_sink\n    table: video_frames\n")


def run(fleet, body, workers, work, time_v=False):
    out = os.path.join(work, "out")
    shutil.rmtree(out, ignore_errors=True)
    p = os.path.join(work, "p.yaml")
    open(p, "w").write(f"drives:\n  path: {fleet}\n  can: [\"can.csv\", \"can.log\"]\noutput:\n  path: {out}\n{body}")
    cmd = [EXE, "run", p, "--workers", str(workers)]
    if time_v:
        cmd = ["/usr/bin/time", "-v"] + cmd
    # The previous run's files (and their removal) reach the disk before this run is timed.
    os.sync()
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        sys.exit(f"{cmd} failed:\n{r.stdout}\n{r.stderr}")
    s = json.load(open(os.path.join(out, "_dashflow_summary.json")))
    rss = None
    if time_v:
        rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", r.stderr).group(1)) / 1024
    return wall, s, rss


def throughput(kind, workers, work, repeat):
    fleet = bf.synth_fleet(MINUTES) if kind == "synth" else x264_dataset_fleet(MINUTES)
    hours = sum(MINUTES) / 60
    print(f"{kind}: {len(MINUTES)} drives, {sum(MINUTES)} min of 720p 30 fps, {workers} workers, "
          f"best of {repeat} interleaved runs", flush=True)
    lerobot = stages(True) + "  - id: lerobot\n    type: lerobot_export\n    input: augment.frames\n"
    auto = stages(True).replace("    offset_file: synth.json\n", "    offset: auto\n")
    assert "offset: auto" in auto
    runs = [("video alone", VIDEO_ONLY), ("dataset", stages(True)), ("dataset, no augmentation", stages(False)),
            ("dataset + LeRobot export", lerobot), ("dataset, offset: auto", auto)]
    results, summaries = {}, {}
    # Interleaved repetitions, the best of each kept: the machine's noise between runs is as
    # large as the differences measured.
    for _ in range(repeat):
        for name, body in runs:
            wall, s, _ = run(fleet, body, workers, work)
            results[name] = min(wall, results.get(name, wall))
            summaries[name] = s
    for name, _ in runs:
        wall, s = results[name], summaries[name]
        rows = s["rows"]
        extra = ""
        if "clips" in rows:
            extra = f", {s['clips']} clips (+{sum(s.get('augmented_clips', {}).values())} augmented), {rows.get('frames', 0)} frame rows"
        print(f"  {name:26s} wall {wall:7.1f} s  {hours / (wall / 3600):6.1f}x real time{extra}", flush=True)
    v = results["video alone"]
    print(f"  dataset / video alone: {results['dataset'] / v:.2f} (goal <= 1.10); "
          f"without augmentation {results['dataset, no augmentation'] / v:.2f}; "
          f"with the LeRobot export {results['dataset + LeRobot export'] / v:.2f}", flush=True)
    print(f"  offset: auto / offsets from synth.json: {results['dataset, offset: auto'] / results['dataset']:.3f} "
          "(goal <= 1.05)", flush=True)


def memory(workers, work):
    rows = []
    for minutes in (5, 30):
        d = os.path.join(bf.CACHE, f"synth-one-{minutes}min")
        if not os.path.isdir(d):
            subprocess.run([EXE, "synth", d + ".tmp", "--drives", "1", "--minutes", str(minutes), "--seed", "7"],
                           check=True, capture_output=True)
            os.rename(d + ".tmp", d)
        body = stages(True).replace(DBC, os.path.join(d, "dashflow_synth.dbc"))
        wall, s, rss = run(d, body, workers, work, time_v=True)
        rows.append((minutes, rss, wall, s["clips"]))
        print(f"  one {minutes:2d}-minute drive: peak RSS {rss:6.1f} MiB, wall {wall:6.1f} s, {s['clips']} clips", flush=True)
    print(f"  peak RSS 30 min / 5 min: {rows[1][1] / rows[0][1]:.2f} (goal <= 1.20)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--fleet", default="both", choices=["synth", "x264", "both"])
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--memory", action="store_true")
    ap.add_argument("--no-throughput", action="store_true")
    ap.add_argument("--repeat", type=int, default=1, help="interleaved runs of each variant; the best is kept")
    a = ap.parse_args()
    subprocess.run(["cargo", "build", "--release", "--locked", "-q"], cwd=ROOT, check=True)
    work = os.path.join(bf.CACHE, "dataset-runs")
    os.makedirs(work, exist_ok=True)
    if not a.no_throughput:
        for kind in (["synth", "x264"] if a.fleet == "both" else [a.fleet]):
            throughput(kind, a.workers, work, a.repeat)
    if a.memory:
        print(f"memory ({a.workers} workers):")
        memory(a.workers, work)


if __name__ == "__main__":
    main()
