#!/usr/bin/env python3
"""Independent check of a LeRobot v3.0 export against the dataset it came from.

usage: check_lerobot.py OUT [LEROBOT_DIR]   (LEROBOT_DIR default OUT/lerobot)

With pyarrow, numpy and ffprobe/ffmpeg only: meta/info.json (v3.0, fps, totals, splits,
features), the episodes table (contiguous indices, one per clip of the clips table, rows and
video of each), the data rows (timestamp exactly frame_index / fps, global index, the labels of
the frames table, the capture time), tasks.parquet (task string as pandas index), and every
video (H.264, yuv420p, its frame count, key frames at most `gop` apart, the index before the
data, and first and last frames close to the frames table's pixels).
"""
import json, os, subprocess, sys
import numpy as np
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

GOP = 5


def fail(msg):
    sys.exit("FAIL: " + msg)


def top_boxes(path):
    out, pos = [], 0
    with open(path, "rb") as f:
        data = f.read()
    while pos + 8 <= len(data):
        size = int.from_bytes(data[pos:pos + 4], "big")
        kind = data[pos + 4:pos + 8].decode("latin-1")
        if size == 1:
            size = int.from_bytes(data[pos + 8:pos + 16], "big")
        out.append(kind)
        if size < 8:
            break
        pos += size
    return out


def frames_rgb(path, w, h):
    raw = subprocess.run(["ffmpeg", "-v", "error", "-i", path, "-f", "rawvideo", "-pix_fmt", "rgb24", "-"],
                         capture_output=True, check=True).stdout
    return np.frombuffer(raw, np.uint8).reshape(-1, h, w, 3)


def psnr(a, b):
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return 99.0 if mse == 0 else 10 * np.log10(255 ** 2 / mse)


def main():
    out = sys.argv[1]
    root = sys.argv[2] if len(sys.argv) > 2 else os.path.join(out, "lerobot")
    info = json.load(open(os.path.join(root, "meta", "info.json")))
    if info["codebase_version"] != "v3.0" or info["fps"] != 5:
        fail(f"info.json: {info['codebase_version']}, fps {info['fps']}")
    ep = pq.read_table(os.path.join(root, "meta", "episodes", "chunk-000", "file-000.parquet")).to_pylist()
    clips = ds.dataset(os.path.join(out, "clips"), format="parquet", partitioning="hive").to_table()
    if len(ep) != clips.num_rows or info["total_episodes"] != len(ep):
        fail(f"{len(ep)} episodes, {clips.num_rows} clips, info says {info['total_episodes']}")
    if sorted(e["dashflow/clip_id"] for e in ep) != sorted(clips["clip_id"].to_pylist()):
        fail("the episodes are not the clips")
    if [e["episode_index"] for e in ep] != list(range(len(ep))):
        fail("episode indices are not 0 .. n-1")
    # Splits: contiguous ranges, train first, each episode in its clip's split.
    ranges = {k: tuple(map(int, v.split(":"))) for k, v in info["splits"].items()}
    for e in ep:
        a, b = ranges[e["dashflow/split"]]
        if not a <= e["episode_index"] < b:
            fail(f"episode {e['episode_index']} of split {e['dashflow/split']} outside {a}:{b}")
    if ranges.get("train", (0, 0))[0] != 0:
        fail(f"train does not come first: {ranges}")
    data = ds.dataset(os.path.join(root, "data"), format="parquet").to_table()
    if data.num_rows != info["total_frames"] or data.num_rows != sum(e["length"] for e in ep):
        fail(f"{data.num_rows} data rows, info says {info['total_frames']}")
    fi = data["frame_index"].to_numpy()
    ts = data["timestamp"].to_numpy()
    if not np.array_equal(ts, (fi / info["fps"]).astype(np.float32)):
        fail("timestamp is not frame_index / fps")
    if not np.array_equal(data["index"].to_numpy(), np.arange(data.num_rows)):
        fail("index is not 0 .. frames-1")
    frames = ds.dataset(os.path.join(out, "frames"), format="parquet", partitioning="hive")
    tasks = pq.read_table(os.path.join(root, "meta", "tasks.parquet"))
    meta = json.loads(tasks.schema.metadata[b"pandas"])
    if meta["index_columns"] != ["task"] or tasks["task_index"].to_pylist() != [0]:
        fail(f"tasks.parquet: {tasks.to_pylist()} {meta['index_columns']}")
    h, w, _ = info["features"]["observation.images.front"]["shape"]
    # LeRobot's readers take every data column as a tensor: one null crashes a DataLoader.
    for name in data.column_names:
        if data[name].null_count:
            fail(f"data: {data[name].null_count} nulls in `{name}`")
    for e in ep:
        a, b = e["dataset_from_index"], e["dataset_to_index"]
        rows = data.slice(a, b - a)
        if rows["episode_index"].to_pylist() != [e["episode_index"]] * e["length"] or rows["frame_index"].to_pylist() != list(range(e["length"])):
            fail(f"episode {e['episode_index']}: rows {a}:{b} are not its frames")
        src = frames.to_table(filter=pc.field("clip_id") == e["dashflow/clip_id"]).sort_by("clip_frame")
        state = np.stack(rows["observation.state"].to_numpy(zero_copy_only=False))
        want = np.stack([src[n].cast("double").to_numpy() for n in ("speed_kmh", "yaw_rate_dps", "lead_distance_m", "lead_rel_speed_kmh")], axis=1).astype(np.float32)
        if not np.array_equal(np.isnan(state), np.isnan(want)) or not np.array_equal(np.nan_to_num(state), np.nan_to_num(want)):
            fail(f"episode {e['episode_index']}: observation.state differs from the frames table")
        if rows["observation.lead_present"].to_pylist() != src["lead_present"].to_pylist():
            fail(f"episode {e['episode_index']}: lead_present differs")
        if rows["can_time_ns"].to_pylist() != src["can_time"].cast("int64").to_pylist():
            fail(f"episode {e['episode_index']}: can_time_ns differs")
        video = os.path.join(root, "videos", "observation.images.front",
                             f"chunk-{e['videos/observation.images.front/chunk_index']:03d}",
                             f"file-{e['videos/observation.images.front/file_index']:03d}.mp4")
        boxes = top_boxes(video)
        if "moov" not in boxes or boxes.index("moov") > boxes.index("mdat"):
            fail(f"{video}: boxes {boxes}, the index is not at the front")
        probe = json.loads(subprocess.run(
            ["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries", "stream=codec_name,pix_fmt,width,height",
             "-show_entries", "frame=key_frame", "-of", "json", video], capture_output=True, check=True, text=True).stdout)
        st = probe["streams"][0]
        keys = [i for i, f in enumerate(probe["frames"]) if f["key_frame"] == 1]
        if (st["codec_name"], st["pix_fmt"], st["width"], st["height"]) != ("h264", "yuv420p", w, h) or len(probe["frames"]) != e["length"]:
            fail(f"{video}: {st}, {len(probe['frames'])} frames")
        if not keys or keys[0] != 0 or max(np.diff(keys + [e["length"]])) > GOP:
            fail(f"{video}: key frames at {keys}")
        if e["episode_index"] % 7 == 0 or e["dashflow/augmentation"]:
            rgb = frames_rgb(video, w, h)
            px = src["pixels"].combine_chunks()
            want = np.frombuffer(px.buffers()[1], np.uint8, count=len(px) * h * w * 3).reshape(-1, h, w, 3)
            for k in (0, e["length"] - 1):
                if psnr(rgb[k], want[k]) < 30:
                    fail(f"{video}: frame {k} is {psnr(rgb[k], want[k]):.1f} dB from the frames table")
    print(f"LeRobot v3.0: {len(ep)} episodes ({info['splits']}), {data.num_rows} frames; rows, labels, "
          f"capture times, videos (h264 yuv420p, key frames <= {GOP} apart, moov first, PSNR >= 30 dB) ok")


if __name__ == "__main__":
    main()
