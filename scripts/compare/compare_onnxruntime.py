#!/usr/bin/env python3
"""Compare dashflow's inference with Python onnxruntime on the same model, frames, threads and
batch size: the encoder's throughput, normalisation included (frames arrive as RGB bytes on
both sides, as a decoder gives them).

usage: scripts/compare/compare_onnxruntime.py [--threads T] [--batch B] [--frames N] [--models DIR] [--video FILE]

Frames: N frames of the shared highway clip (../shared/data, looped if short) decoded by ffmpeg
to 256 x 256 rgb24, or of a GStreamer test pattern without it. Python: per batch,
numpy (x / 255 - mean) / std to NCHW float32, then InferenceSession.run with
intra_op_num_threads = T, inter 1, spinning off (as dashflow's sessions). dashflow:
`dashflow bench-infer` (lookup-table normalisation, ort 2.0.0-rc.15, the same
libonnxruntime). Best of 3 passes each after a warm-up pass; prints frames/s and the ratio
dashflow / Python (target: 1.0 or better), and checks both give the same latents.
"""
import argparse, glob, os, re, subprocess, sys, time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32).reshape(1, 3, 1, 1)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32).reshape(1, 3, 1, 1)


def frames_file(n, video, out):
    path = os.path.join(out, f"frames_{n}.rgb")
    if os.path.exists(path) and os.path.getsize(path) == n * 256 * 256 * 3:
        return path, f"{path} (cached)"
    os.makedirs(out, exist_ok=True)
    if video:
        cmd = ["ffmpeg", "-v", "error", "-stream_loop", "-1", "-i", video, "-vf", "fps=5,scale=256:256",
               "-frames:v", str(n), "-pix_fmt", "rgb24", "-f", "rawvideo", path]
        src = os.path.basename(video)
    else:
        cmd = ["gst-launch-1.0", "-q", "videotestsrc", f"num-buffers={n}", "pattern=ball", "!",
               "video/x-raw,format=RGB,width=256,height=256", "!", "filesink", f"location={path}"]
        src = "GStreamer test pattern"
    subprocess.run(cmd, check=True)
    return path, src


def python_pass(sess, raw, batch):
    total, run = 0.0, 0.0
    t0 = time.perf_counter()
    for i in range(0, len(raw), batch):
        x = raw[i:i + batch].astype(np.float32).transpose(0, 3, 1, 2) / 255.0
        x = ((x - MEAN) / STD).astype(np.float32)
        r = time.perf_counter()
        y = sess.run(["latent"], {"image": x})[0]
        run += time.perf_counter() - r
        total += float(y.astype(np.float64).sum())
    return time.perf_counter() - t0, total, run


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--models", default=os.path.join(ROOT, "target", "bench-models"))
    ap.add_argument("--video", default=None)
    a = ap.parse_args()
    import onnxruntime as ort

    model = os.path.join(a.models, "encoder.onnx")
    if not os.path.exists(model):
        subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "make_models.py"), "--out", a.models, "--no-reference"], check=True)
    video = a.video
    if video is None:
        found = sorted(glob.glob(os.path.join(ROOT, "..", "shared", "data", "**", "*.mp4"), recursive=True))
        video = found[0] if found else None
    path, src = frames_file(a.frames, video, os.path.join(ROOT, "target", "bench-infer"))
    raw = np.fromfile(path, dtype=np.uint8).reshape(-1, 256, 256, 3)
    subprocess.run(["cargo", "build", "--release", "--locked", "-q"], cwd=ROOT, check=True)
    exe = os.path.join(ROOT, "target", "release", "dashflow")

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = a.threads
    opts.inter_op_num_threads = 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sess = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
    python_pass(sess, raw, a.batch)  # warm-up
    py = min((python_pass(sess, raw, a.batch) for _ in range(3)), key=lambda r: r[0])

    env = dict(os.environ, ORT_DYLIB_PATH=os.path.join(os.path.dirname(ort.__file__), "capi", f"libonnxruntime.so.{ort.__version__}"))
    out = subprocess.run([exe, "bench-infer", model, path, "--batch", str(a.batch), "--threads", str(a.threads), "--repeat", "3"],
                         capture_output=True, text=True, check=True, env=env).stdout
    secs = float(re.search(r" seconds=([\d.]+)", out).group(1))
    run_secs = float(re.search(r"run_seconds=([\d.]+)", out).group(1))
    checksum = float(re.search(r"checksum=([-\d.e+]+)", out).group(1))
    n = len(raw)
    print(f"model: {model}; onnxruntime {ort.__version__}; frames: {n} of {src}; batch {a.batch}; threads {a.threads}")
    print(f"python onnxruntime: {n / py[0]:7.1f} frames/s ({py[0]:.2f} s)")
    print(f"dashflow (ort):     {n / secs:7.1f} frames/s ({secs:.2f} s)")
    print(f"ratio dashflow / python: {py[0] / secs:.2f}")
    print(f"model time alone (normalisation left out): python {py[2]:.2f} s, dashflow {run_secs:.2f} s, ratio {py[2] / run_secs:.2f}")
    rel = abs(checksum - py[1]) / max(abs(py[1]), 1e-12)
    print(f"latent checksum: python {py[1]:.6e}, dashflow {checksum:.6e} (relative difference {rel:.1e})")
    if rel > 1e-4:
        sys.exit("the two runs gave different latents")


if __name__ == "__main__":
    main()
