#!/usr/bin/env python3
"""The whole benchmark pipeline over a fleet, with the encoder's cost shown separately.

usage: scripts/bench/bench_inference.py [--fleet synth|x264|both] [--workers 2] [--repeat N] [--models DIR]

Fleets: scripts/bench/bench_dataset.py's (10 drives of uneven length, 40 min of 720p 30 fps:
`dashflow synth` video, or the shared highway clip as x264 8 Mbit/s with B-frames). For each
fleet, on W workers, interleaved, best of N:
  labels only    pipelines/bench.yaml up to the clips: CAN read and decode, video_decode
                 (256 x 256, 5 fps), align, split, clip (40 s), the `truth` table;
  + encoder      the same with the CNN encoder over every clip frame (latents dropped);
  whole bench    the shipped pipeline: encoder, the four heads (baseline, GRU, LSTM,
                 transformer), score, the predictions and metrics tables and the report.
and prints wall time, hours of drive per hour of wall, and each model's time from the run
summary (`inference`: seconds inside ONNX Runtime, summed over workers).
"""
import argparse, os, re, subprocess, sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_dataset as bd  # noqa: E402
import bench_fleet as bf  # noqa: E402

ROOT = bf.ROOT


def variants(models):
    shipped = open(os.path.join(ROOT, "pipelines", "bench.yaml")).read()
    body = shipped[shipped.index("stages:"):].replace("${DASHFLOW_SYNTH:-../out/synth}/dashflow_synth.dbc", bd.DBC)
    body = body.replace("${DASHFLOW_MODELS:-../out/models}", models)
    head, rest = body.split("  - id: cnn\n", 1)
    cnn = "  - id: cnn\n" + rest[:rest.index("  # The heads see")]
    truth = ("  - id: truth\n    type: select\n    input: clip.frames\n    columns: [split, clip_id, clip_frame, can_time, speed_kmh]\n"
             "  - id: truth_sink\n    type: parquet_sink\n    input: truth\n    table: truth\n    partition_by: split\n")
    enc_truth = truth.replace("input: clip.frames", "input: cnn")
    return [("labels only", head + truth), ("+ encoder", head + cnn + enc_truth),
            ("whole bench", body)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--fleet", choices=["synth", "x264", "both"], default="both")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--models", default=os.path.join(ROOT, "target", "bench-models"))
    a = ap.parse_args()
    if not os.path.exists(os.path.join(a.models, "head_transformer.onnx")):
        subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "make_models.py"), "--out", a.models, "--no-reference"], check=True)
    subprocess.run(["cargo", "build", "--release", "--locked", "-q"], cwd=ROOT, check=True)
    work = os.path.join(bf.CACHE, "inference-runs")
    os.makedirs(work, exist_ok=True)
    hours = sum(bd.MINUTES) / 60
    for kind in (["synth", "x264"] if a.fleet == "both" else [a.fleet]):
        fleet = bf.synth_fleet(bd.MINUTES) if kind == "synth" else bd.x264_dataset_fleet(bd.MINUTES)
        print(f"{kind}: {len(bd.MINUTES)} drives, {sum(bd.MINUTES)} min of 720p 30 fps, {a.workers} workers, best of {a.repeat}", flush=True)
        best, summaries = {}, {}
        for _ in range(a.repeat):
            for name, body in variants(a.models):
                wall, s, _ = bd.run(fleet, body, a.workers, work)
                if wall < best.get(name, float("inf")):
                    best[name], summaries[name] = wall, s
        for name, _ in variants(a.models):
            wall, s = best[name], summaries[name]
            models = "; ".join(f"{m} {v['frames']} frames {v['model_s']:.1f} s" for m, v in s.get("inference", {}).items())
            print(f"  {name:12s} wall {wall:7.1f} s  {hours / (wall / 3600):5.1f}x real time  {s['clips']} clips"
                  + (f"  [{models}]" if models else ""), flush=True)
        enc = summaries["whole bench"]["inference"]["encoder"]
        print(f"  encoder: {enc['frames']} frames, {enc['model_s']:.1f} s in ONNX Runtime over {a.workers} workers "
              f"({enc['frames'] / enc['model_s'] * a.workers:.0f} frames/s per process); "
              f"+ encoder - labels only: {best['+ encoder'] - best['labels only']:.1f} s of wall; "
              f"heads, score and report: {best['whole bench'] - best['+ encoder']:.1f} s of wall", flush=True)


if __name__ == "__main__":
    main()
