"""Training as the paper ran it: a grid of runs (encoders x batch sizes x learning rates), each an
encoder trained with every head at once (the heads' losses summed), Adam, a number of epochs.

Losses, per head and attribute: lead present a logit under binary cross-entropy; the regressions
a mean squared error in units of the training split's standard deviation of the label (so that no
label outweighs another); each masked where its label is null, and lead distance and relative
speed only on frames with a lead car, as the benchmark scores them. Each epoch takes, for every
training clip, one of the clip and its augmented copies (flipped, reversed), drawn from the seed;
the validation split is only ever evaluated, on its original clips.

Per run, in `OUT/runs/<run>/`: `checkpoint.pt` after every epoch (a killed run resumes from it),
`validation.json` (the last epoch's validation scores, as the benchmark report writes them),
`onnx/` (the exported models). `OUT/losses.parquet`: per run, epoch, head, split and attribute,
the loss in the labels' units (MSE; BCE for lead present) and the accuracy where there is one.
"""

import dataclasses
import hashlib
import json
import math
import os
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
import torch.nn.functional as F

from . import LABELS, LEAD_PRESENT, MEAN, OUTPUTS, REGRESSIONS, STD
from .data import Clips
from .export import export
from .models import HEADS, Model

ENCODERS = {"frame": 1, "pair": 2}
# As the align stage's `rel_speed_class_kmh` in the pipelines.
CLASS_KMH = 2.0


@dataclasses.dataclass
class Config:
    dataset: str = "out/dataset"
    out: str = "out/train"
    encoders: list = dataclasses.field(default_factory=lambda: ["frame"])
    heads: list = dataclasses.field(default_factory=lambda: list(HEADS))
    batch_sizes: list = dataclasses.field(default_factory=lambda: [1, 2])
    learning_rates: list = dataclasses.field(default_factory=lambda: [1e-3, 1e-5])
    epochs: int = 10
    # Stop a run before an epoch that would end after this many minutes (null: no limit).
    minutes: float = None
    seed: int = 0
    device: str = "cpu"
    threads: int = 0
    channels: list = dataclasses.field(default_factory=lambda: [3, 32, 64, 64, 128, 256])
    blocks: list = dataclasses.field(default_factory=lambda: [1, 1, 2, 2, 4, 4])
    hidden: int = 512
    # Train on windows of this many consecutive frames of each clip (null: whole clips).
    window: int = None
    # Gradients are clipped to this norm (the sum over every head's loss).
    clip: float = 1.0
    # `constant` (the paper's) or `cosine`: the learning rate decays to 0 over `epochs`.
    schedule: str = "constant"
    export: bool = True

    @classmethod
    def load(cls, path=None, **overrides):
        values = {}
        if path:
            with open(path) as f:
                text = f.read()
            if path.endswith((".yaml", ".yml")):
                import yaml

                values = yaml.safe_load(text) or {}
            else:
                values = json.loads(text)
        unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"{path}: unknown keys {', '.join(sorted(unknown))}")
        values.update({k: v for k, v in overrides.items() if v is not None})
        cfg = cls(**values)
        for e in cfg.encoders:
            if e not in ENCODERS:
                raise ValueError(f"unknown encoder `{e}` (frame or pair)")
        for h in cfg.heads:
            if h not in HEADS:
                raise ValueError(f"unknown head `{h}` (one of {', '.join(HEADS)})")
        if cfg.schedule not in ("constant", "cosine"):
            raise ValueError(f"unknown schedule `{cfg.schedule}` (constant or cosine)")
        return cfg


def run_name(encoder, batch_size, lr):
    return f"{encoder}_b{batch_size}_lr{lr:.0e}".replace("e-0", "e-")


def model_name(encoder, head):
    """The model's name in the benchmark pipeline and its report."""
    return head if encoder == "frame" else f"{encoder}_{head}"


def to_input(pixels, device):
    """uint8 `[..., H, W, 3]` -> normalised float `[..., 3, H, W]`, as the pipeline feeds it."""
    x = torch.from_numpy(np.ascontiguousarray(pixels)).to(device)
    x = x.movedim(-1, -3).float() / 255.0
    mean = torch.tensor(MEAN, device=device).view(3, 1, 1)
    std = torch.tensor(STD, device=device).view(3, 1, 1)
    return (x - mean) / std


class Totals:
    """Per head and attribute: summed losses and hits over the frames scored, in the labels'
    units, and how many frames."""

    def __init__(self, heads):
        self.sse = {h: np.zeros(5) for h in heads}
        self.n = {h: np.zeros(5, dtype=np.int64) for h in heads}
        self.hits = {h: np.zeros(2) for h in heads}
        self.n_hits = {h: np.zeros(2, dtype=np.int64) for h in heads}

    def add(self, head, pred, labels, classes=None):
        """`pred` and `labels` float arrays `[frames, 5]` (labels NaN where null)."""
        lead = labels[:, LEAD_PRESENT] == 1
        for k in REGRESSIONS:
            m = ~np.isnan(labels[:, k])
            if k in (3, 4):
                m &= lead
            d = pred[m, k].astype(np.float64) - labels[m, k]
            self.sse[head][k] += float(np.dot(d, d))
            self.n[head][k] += int(m.sum())
        m = ~np.isnan(labels[:, LEAD_PRESENT])
        z, y = pred[m, LEAD_PRESENT].astype(np.float64), labels[m, LEAD_PRESENT]
        self.sse[head][LEAD_PRESENT] += float(np.sum(np.maximum(z, 0) - z * y + np.log1p(np.exp(-np.abs(z)))))
        self.n[head][LEAD_PRESENT] += int(m.sum())
        self.hits[head][0] += float(np.sum((z > 0) == (y == 1)))
        self.n_hits[head][0] += int(m.sum())
        if classes is not None:
            m = np.array([c is not None for c in classes])
            rel = pred[:, 4].astype(np.float64)
            pc = np.where(rel < -CLASS_KMH, "closing", np.where(rel > CLASS_KMH, "opening", "steady"))
            self.hits[head][1] += float(np.sum(pc[m] == classes[m]))
            self.n_hits[head][1] += int(m.sum())

    def loss(self, head, k):
        return self.sse[head][k] / self.n[head][k] if self.n[head][k] else None

    def accuracy(self, head, k):
        return self.hits[head][k] / self.n_hits[head][k] if self.n_hits[head][k] else None

    def report(self, head):
        """The benchmark report's scores (its `_report.json` keys)."""
        acc = [self.accuracy(head, 0), self.accuracy(head, 1)]
        return {
            "mse_speed_kmh": self.loss(head, 0),
            "mse_yaw_rate_dps": self.loss(head, 1),
            "mse_lead_distance_m": self.loss(head, 3),
            "mse_lead_rel_speed_kmh": self.loss(head, 4),
            "accuracy_lead_present": acc[0],
            "accuracy_rel_speed_class": acc[1],
            "n_speed_kmh": int(self.n[head][0]),
            "n_yaw_rate_dps": int(self.n[head][1]),
            "n_lead_distance_m": int(self.n[head][3]),
            "n_lead_rel_speed_kmh": int(self.n[head][4]),
            "n_lead_present": int(self.n_hits[head][0]),
            "n_lead_rel_speed_class": int(self.n_hits[head][1]),
        }


def masked_loss(pred, labels, std):
    """The training loss of one head's outputs `[B, T, 5]` against labels `[B, T, 5]`."""
    total = pred.new_zeros(())
    lead = labels[..., LEAD_PRESENT] == 1
    for k in REGRESSIONS:
        m = ~torch.isnan(labels[..., k])
        if k in (3, 4):
            m = m & lead
        if m.any():
            total = total + (((pred[..., k][m] - labels[..., k][m]) / std[k]) ** 2).mean()
    m = ~torch.isnan(labels[..., LEAD_PRESENT])
    if m.any():
        total = total + F.binary_cross_entropy_with_logits(pred[..., LEAD_PRESENT][m], labels[..., LEAD_PRESENT][m])
    return total


def evaluate(model, clips, device, heads):
    """Every original clip of `clips` through the model: the totals per head."""
    totals = Totals(heads)
    model.eval()
    with torch.no_grad():
        for i in clips.originals():
            pixels, labels = clips.clip(i)
            c = clips.clips[i]
            out = model(to_input(pixels[None], device))
            for h in heads:
                totals.add(h, out[h][0].cpu().numpy(), labels, clips.classes[c["start"] : c["end"]])
    return totals


def _fingerprint(cfg, encoder, bs, lr):
    keys = ["dataset", "heads", "seed", "channels", "blocks", "hidden", "window", "clip", "schedule"]
    blob = json.dumps({k: getattr(cfg, k) for k in keys} | {"encoder": encoder, "bs": bs, "lr": lr}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _save(obj, path):
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def loss_rows(run, encoder, bs, lr, epoch, split, totals, heads):
    rows = []
    for h in heads:
        for k, label in enumerate(LABELS):
            acc = totals.accuracy(h, 0) if k == LEAD_PRESENT else None
            rows.append({
                "run": run, "encoder": encoder, "batch_size": bs, "learning_rate": lr,
                "model": model_name(encoder, h), "head": h, "epoch": epoch, "split": split,
                "attribute": label, "loss": totals.loss(h, k), "accuracy": acc, "frames": int(totals.n[h][k]),
            })
    return rows


LOSS_SCHEMA = pa.schema([
    ("run", pa.string()), ("encoder", pa.string()), ("batch_size", pa.int32()), ("learning_rate", pa.float64()),
    ("model", pa.string()), ("head", pa.string()), ("epoch", pa.int32()), ("split", pa.string()),
    ("attribute", pa.string()), ("loss", pa.float64()), ("accuracy", pa.float64()), ("frames", pa.int64()),
])


def write_losses(out, rows):
    path = os.path.join(out, "losses.parquet")
    table = pa.Table.from_pylist(rows, schema=LOSS_SCHEMA)
    tmp = path + ".tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return path


def _batches(train, rng, bs, window):
    """One epoch's batches: lists of (clip index, first frame, frames)."""
    groups = train.variants()
    order = rng.permutation(len(groups))
    picks = []
    for g in order:
        i = groups[g][rng.integers(len(groups[g]))]
        c = train.clips[i]
        n = c["end"] - c["start"]
        if window and window < n:
            for a in range(0, n - window + 1, window):
                picks.append((i, a, window))
        else:
            picks.append((i, 0, n))
    if window:
        picks = [picks[j] for j in rng.permutation(len(picks))]
    # Only sequences of one length go into one batch.
    by_len = {}
    for p in picks:
        by_len.setdefault(p[2], []).append(p)
    return [v[j : j + bs] for v in by_len.values() for j in range(0, len(v), bs)]


def train_run(cfg, encoder, bs, lr, train, val, mean, std, log=print):
    """One run of the grid, resumed from its checkpoint where there is one. Returns its loss
    rows and its last validation totals."""
    run = run_name(encoder, bs, lr)
    folder = os.path.join(cfg.out, "runs", run)
    os.makedirs(folder, exist_ok=True)
    ckpt_path = os.path.join(folder, "checkpoint.pt")
    fp = _fingerprint(cfg, encoder, bs, lr)
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    model = Model(cfg.heads, mean.tolist(), std.tolist(), cfg.channels, cfg.blocks, cfg.hidden, ENCODERS[encoder]).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    rows, start, elapsed = [], 0, 0.0
    if os.path.exists(ckpt_path):
        ckpt = torch.load(ckpt_path, map_location=device, weights_only=False)
        if ckpt["fingerprint"] != fp:
            raise RuntimeError(f"{ckpt_path}: a checkpoint of another configuration; use another `out` or delete it")
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        rows, start, elapsed = ckpt["rows"], ckpt["epoch"] + 1, ckpt["elapsed_s"]
        log(f"{run}: resumed after epoch {ckpt['epoch'] + 1}")
    std_t = torch.tensor(std, dtype=torch.float32, device=device)
    last_epoch_s = 0.0
    for epoch in range(start, cfg.epochs):
        if cfg.minutes is not None and elapsed + last_epoch_s > cfg.minutes * 60:
            log(f"{run}: stopped before epoch {epoch + 1}: {elapsed / 60:.1f} of {cfg.minutes} minutes spent")
            break
        t0 = time.monotonic()
        # Each epoch's draws come from the seed and the epoch alone, so a resumed run draws what
        # an uninterrupted one would.
        rng = np.random.default_rng([cfg.seed, epoch, bs, int(round(-math.log10(lr) * 100)), ENCODERS[encoder]])
        torch.manual_seed(int(rng.integers(2**62)))
        if cfg.schedule == "cosine":
            for group in opt.param_groups:
                group["lr"] = lr * 0.5 * (1 + math.cos(math.pi * epoch / cfg.epochs))
        totals = Totals(cfg.heads)
        model.train()
        for batch in _batches(train, rng, bs, cfg.window):
            pix = np.stack([train.pixels[train.clips[i]["start"] + a : train.clips[i]["start"] + a + n] for i, a, n in batch])
            lab = np.stack([train.labels[train.clips[i]["start"] + a : train.clips[i]["start"] + a + n] for i, a, n in batch])
            labels = torch.from_numpy(lab).to(device)
            out = model(to_input(pix, device))
            loss = sum(masked_loss(out[h], labels, std_t) for h in cfg.heads)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            # One head whose loss spikes (a post-norm transformer early on) would otherwise wreck
            # the encoder the others share.
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
            opt.step()
            flat = lab.reshape(-1, 5)
            for h in cfg.heads:
                totals.add(h, out[h].detach().reshape(-1, 5).cpu().numpy(), flat)
        vtot = evaluate(model, val, device, cfg.heads)
        rows += loss_rows(run, encoder, bs, lr, epoch + 1, "train", totals, cfg.heads)
        rows += loss_rows(run, encoder, bs, lr, epoch + 1, "validation", vtot, cfg.heads)
        last_epoch_s = time.monotonic() - t0
        elapsed += last_epoch_s
        _save({"fingerprint": fp, "epoch": epoch, "model": model.state_dict(), "optimizer": opt.state_dict(),
               "rows": rows, "elapsed_s": elapsed}, ckpt_path)
        _save_validation(folder, run, encoder, vtot, cfg.heads, epoch + 1)
        log(progress(run, epoch + 1, cfg.epochs, totals, vtot, cfg.heads, last_epoch_s))
    return model, rows


def _save_validation(folder, run, encoder, totals, heads, epoch):
    doc = {"run": run, "epoch": epoch, "models": {model_name(encoder, h): totals.report(h) for h in heads}}
    tmp = os.path.join(folder, "validation.json.tmp")
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(tmp, os.path.join(folder, "validation.json"))


def progress(run, epoch, epochs, train, val, heads, seconds):
    def fmt(x):
        return "–" if x is None else f"{x:.3g}"

    parts = []
    for h in heads:
        parts.append(
            f"{h}: speed {fmt(val.loss(h, 0))} yaw {fmt(val.loss(h, 1))} dist {fmt(val.loss(h, 3))} "
            f"present {fmt(val.accuracy(h, 0))}"
        )
    train_speed = fmt(np.mean([train.loss(h, 0) or 0 for h in heads]))
    return f"{run} epoch {epoch}/{epochs} ({seconds:.0f} s; train speed MSE {train_speed}); validation " + "; ".join(parts)


def main(cfg, log=print):
    """Trains every run of the grid, writes the loss table and exports each run's models."""
    torch.use_deterministic_algorithms(True, warn_only=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    os.makedirs(cfg.out, exist_ok=True)
    with open(os.path.join(cfg.out, "config.json"), "w") as f:
        json.dump(dataclasses.asdict(cfg), f, indent=1)
    t0 = time.monotonic()
    train, val = Clips(cfg.dataset, "train"), Clips(cfg.dataset, "validation")
    if not len(train) or not len(val):
        raise RuntimeError(f"{cfg.dataset}: {len(train)} training and {len(val)} validation clips; both splits need clips")
    mean, std = train.label_moments()
    mean[LEAD_PRESENT], std[LEAD_PRESENT] = 0.0, 1.0
    log(f"{cfg.dataset}: {len(train)} training clips ({train.frames()} frames, augmented copies included), "
        f"{len(val.originals())} validation clips ({val.frames()} frames) at {val.shape[1]}x{val.shape[0]}, "
        f"read in {time.monotonic() - t0:.1f} s")
    rows, summary = [], {}
    for encoder in cfg.encoders:
        for bs in cfg.batch_sizes:
            for lr in cfg.learning_rates:
                model, run_rows = train_run(cfg, encoder, bs, lr, train, val, mean, std, log)
                rows += run_rows
                write_losses(cfg.out, rows)
                run = run_name(encoder, bs, lr)
                if cfg.export:
                    i = val.originals()[0]
                    clip = to_input(val.clip(i)[0][None], torch.device("cpu"))
                    checks = export(model.cpu(), clip, os.path.join(cfg.out, "runs", run, "onnx"))
                    with open(os.path.join(cfg.out, "runs", run, "export.json"), "w") as f:
                        json.dump({"opset": 17, "checks": checks}, f, indent=1)
                    worst = max(c["relative"] for c in checks)
                    log(f"{run}: exported {len(checks)} models, ONNX Runtime within {worst:.2g} of PyTorch")
                summary[run] = json.load(open(os.path.join(cfg.out, "runs", run, "validation.json")))
    with open(os.path.join(cfg.out, "validation.json"), "w") as f:
        json.dump(summary, f, indent=1)
    log(f"{cfg.out}: {len(summary)} runs in {(time.monotonic() - t0) / 60:.1f} min; losses in {cfg.out}/losses.parquet")
    return summary
