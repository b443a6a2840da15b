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

from .labels import Labels

COLUMNS = ["clip_id", "clip_frame", "pixels", "augmentation", "origin_clip", "lead_rel_speed_class"]


class Clips:
    """The clips of one split in memory: `pixels` uint8 `[frames, H, W, 3]`, `labels` float32
    `[frames, labels]` (NaN where null; a binary label as 0 or 1, in the order of `labels`, the
    dataset's `Labels`), `classes` (the relative-speed class), and per clip its id, origin,
    augmentation and row range."""

    def __init__(self, out, split, augmented=True):
        self.names = Labels.of_dataset(out)
        frames_dir = os.path.join(out, "frames")
        if not os.path.isdir(frames_dir):
            raise FileNotFoundError(f"{out}: no `frames` table (run pipelines/dataset.yaml into it)")
        frames = ds.dataset(frames_dir, format="parquet", partitioning="hive")
        field = frames.schema.field("pixels")
        self.shape = tuple(json.loads(field.metadata[b"dashflow.shape"]))
        keep = pc.field("split") == split
        if not augmented:
            keep = keep & pc.field("augmentation").is_null()
        t = frames.to_table(columns=COLUMNS + list(self.names.names), filter=keep)
        t = t.sort_by([("clip_id", "ascending"), ("clip_frame", "ascending")])
        h, w, c = self.shape
        col = t.column("pixels").combine_chunks()
        if col.offset:
            col = pa.concat_arrays([col])
        n = len(col)
        self.pixels = np.frombuffer(col.buffers()[1], np.uint8, count=n * h * w * c).reshape(n, h, w, c)
        self.labels = np.stack([t[k].cast(pa.float32()).fill_null(float("nan")).to_numpy(zero_copy_only=False) for k in self.names.names], axis=1).astype(np.float32)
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
        k = len(self.names)
        mean = np.nanmean(rows, axis=0) if len(rows) else np.zeros(k)
        std = np.nanstd(rows, axis=0) if len(rows) else np.ones(k)
        return np.nan_to_num(mean).astype(np.float64), np.where(np.nan_to_num(std) > 1e-6, np.nan_to_num(std), 1.0)


def previous(clips):
    """Per frame of `clips` (a `Clips`), the row of the frame before it in its clip (the first
    frame's own row): the pair encoder's other frame."""
    prev = np.arange(clips.frames()) - 1
    for c in clips.clips:
        prev[c["start"]] = c["start"]
    return prev


def rows_of(clips, kept):
    """The rows of the clips whose augmentation is in `kept` (None: an original)."""
    spans = [np.arange(c["start"], c["end"]) for c in clips.clips if c["augmentation"] in kept]
    return np.concatenate(spans) if spans else np.zeros(0, dtype=np.int64)


def frame_dataset(clips, frames):
    """A PyTorch `Dataset` of every frame of `clips` (augmented copies included) with its labels,
    for training an encoder on frames shuffled across the whole split. `frames` 2 stacks each
    frame after the one before it. A batch is fetched at once (`__getitems__`): uint8
    `[B, 3 * frames, H, W]` and float32 labels `[B, labels]`; give the `DataLoader`
    `collate_fn=lambda b: b`."""
    import torch
    from torch.utils.data import Dataset

    prev = previous(clips) if frames == 2 else None

    class Frames(Dataset):
        def __len__(self):
            return clips.frames()

        def __getitems__(self, rows):
            rows = np.asarray(rows)
            x = clips.pixels[rows]
            if prev is not None:
                x = np.concatenate([clips.pixels[prev[rows]], x], axis=-1)
            return torch.from_numpy(x).permute(0, 3, 1, 2), torch.from_numpy(clips.labels[rows])

        def __getitem__(self, row):
            x, y = self.__getitems__([row])
            return x[0], y[0]

    return Frames()


def clip_batches(clips, batch_size, rng, kept=None):
    """One epoch's batches of whole clips (lists of clip indices), clips of one length to a
    batch: for every original clip one of it and its augmented copies whose augmentation is in
    `kept` (all with None), drawn from `rng`."""
    picks = []
    for g in clips.variants():
        g = [i for i in g if kept is None or clips.clips[i]["augmentation"] in kept]
        if g:
            picks.append(g[rng.integers(len(g))])
    picks = [picks[j] for j in rng.permutation(len(picks))]
    by_len = {}
    for i in picks:
        c = clips.clips[i]
        by_len.setdefault(c["end"] - c["start"], []).append(i)
    batches = [v[j : j + batch_size] for v in by_len.values() for j in range(0, len(v), batch_size)]
    return [batches[j] for j in rng.permutation(len(batches))]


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
