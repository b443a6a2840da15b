#!/usr/bin/env python3
"""Per-frame PSNR between dashflow's decoded frames and an independent decode by ffmpeg.

usage: psnr_vs_ffmpeg.py FRAMES_DIR VIDEO [--min-db 30]
The reference is made by ffmpeg (Debian's package) from the same source frames, scaled to the
same size:
  ffmpeg -i VIDEO -an -vf "select=not(mod(n\,STEP)),scale=W:H:flags=bilinear" -fps_mode passthrough
         -pix_fmt rgb24 -f rawvideo -
where STEP = source fps / 5: on a 25 fps file every 5th frame is the one at exactly k/5 s, which
dashflow takes as "the latest frame at or before k/5 s". (ffmpeg's own fps filter keeps the last
frame of each rounding slot instead, another frame.) Prints one line per frame and the minimum;
exits 1 if any frame is below the threshold or the frame counts differ.
"""
import argparse, json, subprocess, sys
import numpy as np
import pyarrow.dataset as ds


def frames_array(table):
    """The pixels column as an (n, H, W, 3) uint8 array, without a copy: each value is a frame's
    row-major RGB bytes, its shape in the field metadata."""
    field = table.schema.field("pixels")
    h, w, c = json.loads(field.metadata[b"dashflow.shape"])
    col = table.column("pixels").combine_chunks()
    return np.frombuffer(col.buffers()[1], np.uint8, count=len(col) * h * w * c).reshape(-1, h, w, c)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("frames")
    ap.add_argument("video")
    ap.add_argument("--min-db", type=float, default=30.0)
    ap.add_argument("--step", type=int, default=5, help="source frames per output frame")
    a = ap.parse_args()
    t = ds.dataset(a.frames, format="parquet", partitioning="hive").to_table().sort_by("frame_index")
    ours = frames_array(t)
    n, h, w, _ = ours.shape
    vf = f"select=not(mod(n\\,{a.step})),scale={w}:{h}:flags=bilinear"
    raw = subprocess.run(["ffmpeg", "-v", "error", "-i", a.video, "-an", "-vf", vf, "-fps_mode", "passthrough",
                          "-pix_fmt", "rgb24", "-f", "rawvideo", "-"], capture_output=True, check=True).stdout
    ref = np.frombuffer(raw, np.uint8).reshape(-1, h, w, 3)
    print(f"dashflow {n} frames, ffmpeg {len(ref)} frames")
    worst = float("inf")
    for k in range(min(n, len(ref))):
        mse = np.mean((ours[k].astype(np.float64) - ref[k].astype(np.float64)) ** 2)
        psnr = float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)
        worst = min(worst, psnr)
        print(f"frame {k:3d}: {psnr:6.2f} dB")
    print(f"minimum PSNR {worst:.2f} dB")
    if n != len(ref) or worst < a.min_db:
        sys.exit(1)


if __name__ == "__main__":
    main()
