"""A dashflow dataset's clips, read with pyarrow: the `frames` and `clips` tables that
`pipelines/dataset.yaml` writes (Hive-partitioned `split=S/drive=D`), pixels as they were
decoded, labels as the dataset keeps them (null where a label is unknown, or dropped by an
augmentation: a time-reversed clip keeps only lead present and lead distance). Nothing here
recomputes a label.
"""

import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds

from . import LABELS

COLUMNS = ["clip_id", "clip_frame", "pixels", "augmentation", "origin_clip", "lead_rel_speed_class"] + LABELS


class Clips:
    """The clips of one split in memory: `pixels` uint8 `[frames, H, W, 3]`, `labels` float32
    `[frames, 5]` (NaN where null; lead present as 0 or 1), `classes` (the relative-speed class),
    and per clip its id, origin, augmentation and row range."""

    def __init__(self, out, split, augmented=True):
        frames_dir = os.path.join(out, "frames")
        if not os.path.isdir(frames_dir):
            raise FileNotFoundError(f"{out}: no `frames` table (run pipelines/dataset.yaml into it)")
        frames = ds.dataset(frames_dir, format="parquet", partitioning="hive")
        field = frames.schema.field("pixels")
        self.shape = tuple(json.loads(field.metadata[b"dashflow.shape"]))
        keep = pc.field("split") == split
        if not augmented:
            keep = keep & pc.field("augmentation").is_null()
        t = frames.to_table(columns=COLUMNS, filter=keep)
        t = t.sort_by([("clip_id", "ascending"), ("clip_frame", "ascending")])
        h, w, c = self.shape
        col = t.column("pixels").combine_chunks()
        if col.offset:
            col = pa.concat_arrays([col])
        n = len(col)
        self.pixels = np.frombuffer(col.buffers()[1], np.uint8, count=n * h * w * c).reshape(n, h, w, c)
        self.labels = np.stack([t[k].cast(pa.float32()).fill_null(float("nan")).to_numpy(zero_copy_only=False) for k in LABELS], axis=1).astype(np.float32)
        self.classes = np.array(t["lead_rel_speed_class"].to_pylist(), dtype=object)
        ids = t["clip_id"].to_numpy(zero_copy_only=False)
        starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]]) if n else np.array([], dtype=np.int64)
        ends = np.r_[starts[1:], n].astype(np.int64)
        aug = t["augmentation"].to_pylist()
        origin = t["origin_clip"].to_pylist()
        self.split = split
        self.clips = [
            {"clip_id": ids[a], "origin": origin[a] or ids[a], "augmentation": aug[a], "start": int(a), "end": int(b)}
            for a, b in zip(starts, ends)
        ]

    def __len__(self):
        return len(self.clips)

    def frames(self):
        return len(self.pixels)

    def originals(self):
        return [i for i, c in enumerate(self.clips) if c["augmentation"] is None]

    def variants(self):
        """Per original clip (by id), the indices of it and its augmented copies."""
        by_origin = {}
        for i, c in enumerate(self.clips):
            by_origin.setdefault(c["origin"], []).append(i)
        return [sorted(v, key=lambda i: (self.clips[i]["augmentation"] or "")) for _, v in sorted(by_origin.items())]

    def clip(self, i):
        c = self.clips[i]
        return self.pixels[c["start"] : c["end"]], self.labels[c["start"] : c["end"]]

    def label_moments(self):
        """Per label, mean and standard deviation over the original frames where it is known."""
        rows = np.concatenate([self.labels[c["start"] : c["end"]] for c in self.clips if c["augmentation"] is None]) if self.clips else self.labels[:0]
        mean = np.nanmean(rows, axis=0) if len(rows) else np.zeros(5)
        std = np.nanstd(rows, axis=0) if len(rows) else np.ones(5)
        return np.nan_to_num(mean).astype(np.float64), np.where(np.nan_to_num(std) > 1e-6, np.nan_to_num(std), 1.0)


def torch_dataset():
    """`DashflowClips`, the PyTorch `Dataset` of docs/DATASET.md (needs torch)."""
    import torch
    from torch.utils.data import Dataset

    class DashflowClips(Dataset):
        """The clips of one split of a dashflow dataset (OUT is the pipeline's output folder):
        item `i` is `(video [T, 3, H, W] uint8, labels [T, 5] float32 with NaN, clip id)`."""

        def __init__(self, out, split="train", augmented=True):
            self.data = Clips(out, split, augmented)

        def __len__(self):
            return len(self.data)

        def __getitem__(self, i):
            pixels, labels = self.data.clip(i)
            video = torch.from_numpy(np.ascontiguousarray(pixels.transpose(0, 3, 1, 2)))
            return video, torch.from_numpy(labels.copy()), self.data.clips[i]["clip_id"]

    return DashflowClips
