"""The training recipe, in three steps (docs/TRAINING.md):

1. **Encoders on shuffled frames.** Each encoder (`frame`: one frame; `pair`: a frame stacked
   after the one before it) is trained with a per-frame head on batches of frames drawn from
   across the whole training split (the originals and their flipped copies), with a one-cycle
   learning rate and Adam(W). One model learns four labels at once from one batch of many
   drives, where windows of a few clips give a batch of near-identical frames. A colour jitter
   and sideways moves (the same for both frames of a pair, so that they never look like motion)
   are options, off in the recipe.
2. **Latents, once.** The frozen encoder (evaluation mode) turns every frame of both splits into
   its 512 latents.
3. **Heads on whole clips of latents.** Over the latents of whole 200-frame clips, every head
   (`baseline`, `gru`, `lstm`, `transformer`) is trained from scratch at each batch size and
   learning rate of the grid (the paper's {1, 2} x {1e-3, 1e-5}). Each head has its own
   parameters and its gradient is clipped on its own, so no head's loss reaches another's. The
   transformer sees positions 0 to 199 of whole clips, as the benchmark runs it.

Losses, per label: a binary label (lead present) a logit under binary cross-entropy; a regression
a mean squared error in units of the training split's standard deviation of the label (so that no
label outweighs another); each masked where its label is null, and a regression that exists only
with a binary label true (lead distance, relative speed) only where it is true, as the benchmark
scores it. The labels and which is which come from the dataset (`labels.Labels`).

What it writes, under `OUT`: `encoders/<encoder>/checkpoint.pt` (after each epoch; a killed run
resumes from it), `runs/<encoder>_b<batch size>_lr<learning rate>/` with `checkpoint.pt`,
`validation.json` (the benchmark report's keys), `export.json` and `onnx/`; `losses.parquet`
(per run, epoch, model, split and attribute, the loss in the labels' units) and `validation.json`
(every run's).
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
from torch.utils.data import DataLoader

from . import MEAN, STD
from .data import Clips, clip_batches, frame_dataset, rows_of
from .export import export
from .models import HEADS, LATENT, Baseline, Model, PaperEncoder, PlainEncoder, head

ENCODERS = {"frame": 1, "pair": 2}
# As the align stage's `rel_speed_class_kmh` in the pipelines.
CLASS_KMH = 2.0


@dataclasses.dataclass
class Config:
    dataset: str = "out/dataset"
    out: str = "out/train"
    encoders: list = dataclasses.field(default_factory=lambda: ["frame", "pair"])
    heads: list = dataclasses.field(default_factory=lambda: list(HEADS))
    # `plain` (the CPU recipe's encoder) or `paper` (the paper's residual CNN).
    architecture: str = "plain"
    # plain: channels and extra stride-1 convolutions per stage; paper: in-channels and blocks.
    # The defaults are the CPU recipe's (scripts/models/cpu_recipe.yaml).
    channels: list = None
    extra: list = dataclasses.field(default_factory=lambda: [0, 0, 0, 1, 0])
    blocks: list = dataclasses.field(default_factory=lambda: [1, 1, 2, 2, 4, 4])
    dropout: float = 0.0
    # Step 1: the encoders.
    encoder_epochs: int = 5
    encoder_batch: int = 32
    encoder_lr: float = 2e-3
    weight_decay: float = 0.0
    jitter: float = 0.0
    # Each training sample moved sideways by up to this many pixels.
    shift: int = 0
    # Step 3: the heads' grid.
    batch_sizes: list = dataclasses.field(default_factory=lambda: [1, 2])
    learning_rates: list = dataclasses.field(default_factory=lambda: [1e-3, 1e-5])
    head_epochs: int = 8
    # Dropout on the latents while the heads train.
    head_dropout: float = 0.0
    hidden: int = 128
    width: int = 128
    clip: float = 1.0
    # Stop an encoder before an epoch that would end after this many minutes (null: no limit).
    minutes: float = None
    seed: int = 0
    device: str = "cpu"
    threads: int = 0
    # Train the encoders at once, each in a process of its own with its share of the threads.
    parallel: bool = True
    # The augmented copies the encoders train on besides the originals (a reversed clip's
    # frames are its original's, with fewer labels).
    encoder_augmentations: list = dataclasses.field(default_factory=lambda: ["flip"])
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
        if cfg.architecture not in ("plain", "paper"):
            raise ValueError(f"unknown architecture `{cfg.architecture}` (plain or paper)")
        if cfg.channels is None:
            cfg.channels = [32, 64, 96, 128, 160] if cfg.architecture == "plain" else [3, 32, 64, 64, 128, 256]
        return cfg


def run_name(encoder, batch_size, lr):
    return f"{encoder}_b{batch_size}_lr{lr:.0e}".replace("e-0", "e-")


def model_name(encoder, head):
    """The model's name in the benchmark pipeline and its report."""
    return head if encoder == "frame" else f"{encoder}_{head}"


def normalise(x, device):
    """uint8 `[N, 3 * k, H, W]` -> float, scaled to 0..1 and normalised with the ImageNet mean and
    std per colour, as the pipeline feeds it."""
    k = x.shape[1] // 3
    x = x.to(device).float() / 255.0
    mean = torch.tensor(MEAN * k, device=device).view(3 * k, 1, 1)
    std = torch.tensor(STD * k, device=device).view(3 * k, 1, 1)
    return (x - mean) / std


def to_input(pixels, device):
    """uint8 `[..., H, W, 3]` -> normalised float `[..., 3, H, W]`, as the pipeline feeds it."""
    x = torch.from_numpy(np.ascontiguousarray(pixels)).to(device).movedim(-1, -3)
    shape = x.shape
    return normalise(x.reshape(-1, *shape[-3:]), device).reshape(shape)


def jittered(x, amount, gen):
    """uint8 `[N, 3 * k, H, W]` with a colour gain and offset per sample and colour, the same
    for the k frames of a sample."""
    n, c = x.shape[:2]
    gain = 1 + amount * (2 * torch.rand(n, 3, 1, 1, generator=gen) - 1)
    offset = 255 * amount / 2 * (2 * torch.rand(n, 3, 1, 1, generator=gen) - 1)
    k = c // 3
    return (x.float() * gain.repeat(1, k, 1, 1) + offset.repeat(1, k, 1, 1)).clamp(0, 255)


def shifted(x, pixels, gen):
    """`[N, C, H, W]` with each sample moved sideways by up to `pixels` (the same for both frames
    of a pair), the edge column repeated into the gap: the camera a little to one side in its
    lane. Never up or down: the height of the lead car in the picture is its distance."""
    n, w = x.shape[0], x.shape[-1]
    moves = torch.randint(-pixels, pixels + 1, (n,), generator=gen).tolist()
    padded = torch.cat([x[..., :1].expand(*x.shape[:-1], pixels), x, x[..., -1:].expand(*x.shape[:-1], pixels)], dim=-1)
    return torch.stack([padded[i, ..., pixels + m : pixels + m + w] for i, m in enumerate(moves)])


class Loss:
    """The training loss of outputs `[..., labels]` against labels `[..., labels]`, and the
    masks the scores use."""

    def __init__(self, names, train_labels, std):
        self.names = names
        self.conditions = names.conditions(train_labels)
        self.std = torch.tensor(std, dtype=torch.float32)

    def mask(self, labels, k):
        """Where label `k` is scored (numpy or torch)."""
        known = labels[..., k] == labels[..., k]
        b = self.conditions.get(k)
        return known if b is None else known & (labels[..., b] == 1)

    def __call__(self, pred, labels):
        total = pred.new_zeros(())
        for k in self.names.regressions:
            m = self.mask(labels, k)
            if m.any():
                total = total + (((pred[..., k][m] - labels[..., k][m]) / self.std[k]) ** 2).mean()
        for k in self.names.binary:
            m = self.mask(labels, k)
            if m.any():
                total = total + F.binary_cross_entropy_with_logits(pred[..., k][m], labels[..., k][m])
        return total


class Totals:
    """Per model and label: summed losses and hits over the frames scored, in the labels' units,
    with the mean predictor's squared errors beside them (for the skill), and how many frames."""

    def __init__(self, loss, models, mean):
        self.loss_of, self.mean = loss, mean
        k = len(loss.names)
        self.sse = {h: np.zeros(k) for h in models}
        self.base = {h: np.zeros(k) for h in models}
        self.n = {h: np.zeros(k, dtype=np.int64) for h in models}
        self.hits = {h: np.zeros(2) for h in models}
        self.n_hits = {h: np.zeros(2, dtype=np.int64) for h in models}

    def add(self, model, pred, labels, classes=None):
        """`pred` and `labels` float arrays `[frames, labels]` (labels NaN where null)."""
        names = self.loss_of.names
        for k in names.regressions:
            m = self.loss_of.mask(labels, k)
            d = pred[m, k].astype(np.float64) - labels[m, k]
            self.sse[model][k] += float(np.dot(d, d))
            self.base[model][k] += float(np.sum((labels[m, k] - self.mean[k]) ** 2))
            self.n[model][k] += int(m.sum())
        for k in names.binary[:1]:
            m = self.loss_of.mask(labels, k)
            z, y = pred[m, k].astype(np.float64), labels[m, k]
            self.sse[model][k] += float(np.sum(np.maximum(z, 0) - z * y + np.log1p(np.exp(-np.abs(z)))))
            self.n[model][k] += int(m.sum())
            self.hits[model][0] += float(np.sum((z > 0) == (y == 1)))
            self.n_hits[model][0] += int(m.sum())
        if classes is not None and "lead_rel_speed_kmh" in names.names:
            m = np.array([c is not None for c in classes], dtype=bool)
            rel = pred[:, names.index("lead_rel_speed_kmh")].astype(np.float64)
            pc = np.where(rel < -CLASS_KMH, "closing", np.where(rel > CLASS_KMH, "opening", "steady"))
            self.hits[model][1] += float(np.sum(pc[m] == classes[m]))
            self.n_hits[model][1] += int(m.sum())

    def loss(self, model, k):
        return self.sse[model][k] / self.n[model][k] if self.n[model][k] else None

    def skill(self, model, k):
        return 1 - self.sse[model][k] / self.base[model][k] if self.base[model][k] else None

    def accuracy(self, model, j=0):
        return self.hits[model][j] / self.n_hits[model][j] if self.n_hits[model][j] else None

    def report(self, model):
        """The benchmark report's scores (its `_report.json` keys)."""
        names = self.loss_of.names
        doc = {}
        for k in names.regressions:
            doc[f"mse_{names.names[k]}"] = self.loss(model, k)
        for k in names.binary[:1]:
            doc[f"accuracy_{names.names[k]}"] = self.accuracy(model, 0)
        doc["accuracy_rel_speed_class"] = self.accuracy(model, 1)
        for k in names.regressions:
            doc[f"n_{names.names[k]}"] = int(self.n[model][k])
        for k in names.binary[:1]:
            doc[f"n_{names.names[k]}"] = int(self.n_hits[model][0])
        doc["n_lead_rel_speed_class"] = int(self.n_hits[model][1])
        return doc

    def line(self, model):
        """Validation scores in a few words, for the progress lines."""
        names, parts = self.loss_of.names, []
        for k in names.regressions:
            s = self.skill(model, k)
            if s is not None:
                parts.append(f"{short(names.names[k])} {s:.3f}")
        for k in names.binary[:1]:
            if self.accuracy(model, 0) is not None:
                parts.append(f"{short(names.names[k])} {self.accuracy(model, 0):.3f}")
        return " ".join(parts)


def short(label):
    """A label's name without its unit: `speed_kmh` -> `speed`."""
    return label.rsplit("_", 1)[0] if label.endswith(("_kmh", "_dps", "_m")) else label


LOSS_SCHEMA = pa.schema([
    ("run", pa.string()), ("encoder", pa.string()), ("batch_size", pa.int32()), ("learning_rate", pa.float64()),
    ("model", pa.string()), ("head", pa.string()), ("epoch", pa.int32()), ("split", pa.string()),
    ("attribute", pa.string()), ("loss", pa.float64()), ("accuracy", pa.float64()), ("frames", pa.int64()),
])


def loss_rows(run, encoder, bs, lr, epoch, split, totals, models):
    """`models`: {model name in the table: (its name in `totals`, head)}."""
    rows, names = [], totals.loss_of.names
    for name, (key, h) in models.items():
        for k, label in enumerate(names.names):
            acc = totals.accuracy(key, 0) if k in names.binary[:1] else None
            rows.append({
                "run": run, "encoder": encoder, "batch_size": bs, "learning_rate": lr,
                "model": name, "head": h, "epoch": epoch, "split": split,
                "attribute": label, "loss": totals.loss(key, k), "accuracy": acc, "frames": int(totals.n[key][k]),
            })
    return rows


def write_losses(out, rows):
    path = os.path.join(out, "losses.parquet")
    tmp = path + ".tmp"
    pq.write_table(pa.Table.from_pylist(rows, schema=LOSS_SCHEMA), tmp)
    os.replace(tmp, path)
    return path


def _fingerprint(cfg, keys, **extra):
    blob = json.dumps({k: getattr(cfg, k) for k in keys} | extra, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _save(obj, path):
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _load(path, fingerprint, device):
    if not os.path.exists(path):
        return None
    ckpt = torch.load(path, map_location=device, weights_only=False)
    if ckpt["fingerprint"] != fingerprint:
        raise RuntimeError(f"{path}: a checkpoint of another configuration; use another `out` or delete it")
    return ckpt


def one_cycle(step, total, warmup=0.15):
    """The learning rate's factor at `step` of `total`: a linear warm-up, then a cosine to 0."""
    if step < warmup * total:
        return 0.05 + 0.95 * step / (warmup * total)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup * total) / ((1 - warmup) * total))))


def make_encoder(cfg, encoder, shape):
    frames = ENCODERS[encoder]
    if cfg.architecture == "plain":
        return PlainEncoder(shape[:2], cfg.channels, cfg.extra, frames, cfg.dropout)
    return PaperEncoder(cfg.channels, cfg.blocks, frames)


ENCODER_KEYS = ["dataset", "seed", "architecture", "channels", "extra", "blocks", "dropout", "encoder_epochs",
                "encoder_batch", "encoder_lr", "weight_decay", "jitter", "shift", "encoder_augmentations"]


def evaluate_frames(net, data, loss, mean, device, key):
    """Every original frame of `data` (a torch frame dataset over `clips`) through `net`."""
    totals = Totals(loss, [key], mean)
    net.eval()
    with torch.no_grad():
        for x, y in DataLoader(data, batch_size=256, collate_fn=lambda b: b):
            totals.add(key, net(normalise(x, device)).cpu().numpy(), y.numpy())
    return totals


def _encoder_epoch(cfg, net, opt, data, loss, seed, step, total, device):
    """One epoch of step 1 over `data` in an order drawn from `seed`; `step` of `total` is the
    learning rate schedule's. Returns the mean training loss."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    loader = DataLoader(data, batch_size=cfg.encoder_batch, shuffle=True, generator=gen, collate_fn=lambda b: b)
    net.train()
    summed, n = 0.0, 0
    for i, (x, y) in enumerate(loader):
        for group in opt.param_groups:
            group["lr"] = cfg.encoder_lr * one_cycle(step + i, total)
        x = jittered(x, cfg.jitter, gen) if cfg.jitter else x.float()
        x = shifted(x, cfg.shift, gen) if cfg.shift else x
        batch_loss = loss(net(normalise(x, device)), y.to(device))
        opt.zero_grad(set_to_none=True)
        batch_loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        summed, n = summed + float(batch_loss), n + 1
    return summed / max(n, 1)


def train_encoder(cfg, encoder, train, val, mean, std, loss, log=print):
    """Step 1: `encoder` with a per-frame head on shuffled frames. Returns the encoder in
    evaluation mode and its loss rows."""
    folder = os.path.join(cfg.out, "encoders", encoder)
    os.makedirs(folder, exist_ok=True)
    ckpt_path = os.path.join(folder, "checkpoint.pt")
    fp = _fingerprint(cfg, ENCODER_KEYS, encoder=encoder)
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    net = torch.nn.Sequential(make_encoder(cfg, encoder, train.shape), Baseline(mean.tolist(), std.tolist())).to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.encoder_lr, weight_decay=cfg.weight_decay)
    data = torch.utils.data.Subset(frame_dataset(train, ENCODERS[encoder]), rows_of(train, kept_of(cfg)))
    vdata = frame_dataset(val, ENCODERS[encoder])
    steps = math.ceil(len(data) / cfg.encoder_batch)
    total = steps * cfg.encoder_epochs
    rows, start, elapsed, last = [], 0, 0.0, 0.0
    ckpt = _load(ckpt_path, fp, device)
    if ckpt:
        net.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        rows, start, elapsed = ckpt["rows"], ckpt["epoch"] + 1, ckpt["elapsed_s"]
        log(f"{encoder} encoder: resumed after epoch {start}")
    run = f"{encoder}_encoder"
    for epoch in range(start, cfg.encoder_epochs):
        if cfg.minutes is not None and elapsed + last > cfg.minutes * 60:
            log(f"{run}: stopped before epoch {epoch + 1}: {elapsed / 60:.1f} of {cfg.minutes} minutes spent")
            break
        t0 = time.monotonic()
        # Each epoch's draws come from the seed and the epoch alone, so a resumed run draws what
        # an uninterrupted one would.
        seed = cfg.seed * 1000 + epoch * 10 + ENCODERS[encoder]
        train_loss = _encoder_epoch(cfg, net, opt, data, loss, seed, epoch * steps, total, device)
        vtot = evaluate_frames(net, vdata, loss, mean, device, run)
        rows += loss_rows(run, encoder, cfg.encoder_batch, cfg.encoder_lr, epoch + 1, "validation", vtot, {run: (run, "encoder")})
        last = time.monotonic() - t0
        elapsed += last
        _save({"fingerprint": fp, "epoch": epoch, "model": net.state_dict(), "optimizer": opt.state_dict(),
               "rows": rows, "elapsed_s": elapsed}, ckpt_path)
        log(f"{run} epoch {epoch + 1}/{cfg.encoder_epochs} ({last:.0f} s, train loss {train_loss:.3f}); "
            f"validation skill per frame: {vtot.line(run)}")
    enc = net[0].eval()
    for p in enc.parameters():
        p.requires_grad_(False)
    return enc, rows


def kept_of(cfg):
    """The clips the encoders and heads train on: the originals and `encoder_augmentations`."""
    return [None] + list(cfg.encoder_augmentations)


def latents_of(enc, clips, frames, device, kept=None):
    """Step 2: every frame of `clips` (of the clips whose augmentation is in `kept`, the others'
    rows left zero) through the frozen encoder: float32 `[frames, 512]`."""
    rows = np.arange(clips.frames()) if kept is None else rows_of(clips, kept)
    data = torch.utils.data.Subset(frame_dataset(clips, frames), rows)
    z = np.zeros((clips.frames(), LATENT), dtype=np.float32)
    done = 0
    with torch.no_grad():
        for x, _ in DataLoader(data, batch_size=512, collate_fn=lambda b: b):
            z[rows[done : done + len(x)]] = enc(normalise(x, device)).cpu().numpy()
            done += len(x)
    return z


HEAD_KEYS = ["heads", "hidden", "width", "head_epochs", "clip", "head_dropout", "encoder_augmentations"]


def evaluate_heads(heads, z, clips, loss, mean, device, names):
    """Every original clip of `clips` (latents `z`) through every head."""
    totals = Totals(loss, list(names.values()), mean)
    for h in heads.values():
        h.eval()
    with torch.no_grad():
        for i in clips.originals():
            c = clips.clips[i]
            zi = torch.from_numpy(z[c["start"] : c["end"]][None]).to(device)
            labels = clips.labels[c["start"] : c["end"]]
            for k, h in heads.items():
                totals.add(names[k], h(zi)[0].cpu().numpy(), labels, clips.classes[c["start"] : c["end"]])
    return totals


def train_heads(cfg, encoder, bs, lr, fp_encoder, z, vz, train, val, mean, std, loss, log=print):
    """Step 3, one cell of the grid: every head from scratch over whole clips of latents."""
    run = run_name(encoder, bs, lr)
    folder = os.path.join(cfg.out, "runs", run)
    os.makedirs(folder, exist_ok=True)
    ckpt_path = os.path.join(folder, "checkpoint.pt")
    fp = _fingerprint(cfg, HEAD_KEYS, encoder=fp_encoder, bs=bs, lr=lr)
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    heads = {k: head(k, mean.tolist(), std.tolist(), cfg.hidden, cfg.width).to(device) for k in cfg.heads}
    opts = {k: torch.optim.Adam(h.parameters(), lr=lr) for k, h in heads.items()}
    names = {k: model_name(encoder, k) for k in heads}
    rows, start = [], 0
    ckpt = _load(ckpt_path, fp, device)
    if ckpt:
        for k in heads:
            heads[k].load_state_dict(ckpt["heads"][k])
            opts[k].load_state_dict(ckpt["optimizers"][k])
        rows, start = ckpt["rows"], ckpt["epoch"] + 1
        log(f"{run}: resumed after epoch {start}")
    vtot = None
    for epoch in range(start, cfg.head_epochs):
        t0 = time.monotonic()
        rng = np.random.default_rng([cfg.seed, epoch, bs, int(round(-math.log10(lr) * 100)), ENCODERS[encoder]])
        for h in heads.values():
            h.train()
        for batch in clip_batches(train, bs, rng, kept_of(cfg)):
            spans = [(train.clips[i]["start"], train.clips[i]["end"]) for i in batch]
            zb = torch.from_numpy(np.stack([z[a:b] for a, b in spans])).to(device)
            # Latents of frames the encoder was trained on are cleaner than those of new drives:
            # dropping some keeps a head from trusting them more than new drives allow.
            zb = F.dropout(zb, cfg.head_dropout) if cfg.head_dropout else zb
            yb = torch.from_numpy(np.stack([train.labels[a:b] for a, b in spans])).to(device)
            for k, h in heads.items():
                opts[k].zero_grad(set_to_none=True)
                loss(h(zb), yb).backward()
                torch.nn.utils.clip_grad_norm_(h.parameters(), cfg.clip)
                opts[k].step()
        vtot = evaluate_heads(heads, vz, val, loss, mean, device, names)
        rows += loss_rows(run, encoder, bs, lr, epoch + 1, "validation", vtot, {n: (n, k) for k, n in names.items()})
        _save({"fingerprint": fp, "epoch": epoch, "heads": {k: h.state_dict() for k, h in heads.items()},
               "optimizers": {k: o.state_dict() for k, o in opts.items()}, "rows": rows}, ckpt_path)
        log(f"{run} epoch {epoch + 1}/{cfg.head_epochs} ({time.monotonic() - t0:.0f} s); validation skill: "
            + "; ".join(f"{n}: {vtot.line(n)}" for n in names.values()))
    if vtot is None:
        vtot = evaluate_heads(heads, vz, val, loss, mean, device, names)
    doc = {"run": run, "epoch": cfg.head_epochs, "models": {n: vtot.report(n) for n in names.values()}}
    with open(os.path.join(folder, "validation.json"), "w") as f:
        json.dump(doc, f, indent=1)
    return heads, rows


def prepare(cfg, log=print):
    """The dataset's two splits, the training split's label moments and the loss."""
    t0 = time.monotonic()
    train, val = Clips(cfg.dataset, "train"), Clips(cfg.dataset, "validation")
    if not len(train) or not len(val):
        raise RuntimeError(f"{cfg.dataset}: {len(train)} training and {len(val)} validation clips; both splits need clips")
    names = train.names
    mean, std = train.label_moments()
    for k in names.binary:
        mean[k], std[k] = 0.0, 1.0
    h, w, _ = val.shape
    log(f"{cfg.dataset}: {len(train)} training clips ({train.frames()} frames, augmented copies included), "
        f"{len(val.originals())} validation clips ({val.frames()} frames) at {w}x{h}, read in {time.monotonic() - t0:.1f} s")
    return train, val, mean, std, Loss(names, train.labels, std)


def run_encoder(cfg, encoder, data, log=print):
    """One encoder's steps: the encoder, its latents, every cell of the heads' grid, each cell's
    export. Returns its loss rows and its cells' validation documents."""
    train, val, mean, std, loss = data
    device = torch.device(cfg.device)
    rows, summary = [], {}
    t1 = time.monotonic()
    enc, enc_rows = train_encoder(cfg, encoder, train, val, mean, std, loss, log)
    rows += enc_rows
    t2 = time.monotonic()
    z, vz = latents_of(enc, train, ENCODERS[encoder], device, kept_of(cfg)), latents_of(enc, val, ENCODERS[encoder], device)
    log(f"{encoder} encoder: {(t2 - t1) / 60:.1f} min; latents in {time.monotonic() - t2:.0f} s")
    fp_encoder = _fingerprint(cfg, ENCODER_KEYS, encoder=encoder)
    for bs in cfg.batch_sizes:
        for lr in cfg.learning_rates:
            t3 = time.monotonic()
            heads, head_rows = train_heads(cfg, encoder, bs, lr, fp_encoder, z, vz, train, val, mean, std, loss, log)
            rows += head_rows
            run = run_name(encoder, bs, lr)
            log(f"{run}: heads in {time.monotonic() - t3:.0f} s")
            if cfg.export:
                model = Model(enc, heads, ENCODERS[encoder]).cpu().eval()
                clip = to_input(val.clip(val.originals()[0])[0][None], torch.device("cpu"))
                checks = export(model, clip, os.path.join(cfg.out, "runs", run, "onnx"))
                with open(os.path.join(cfg.out, "runs", run, "export.json"), "w") as f:
                    json.dump({"opset": 17, "checks": checks}, f, indent=1)
                worst = max(c["relative"] for c in checks)
                log(f"{run}: exported {len(checks)} models, ONNX Runtime within {worst:.2g} of PyTorch")
            with open(os.path.join(cfg.out, "runs", run, "validation.json")) as f:
                summary[run] = json.load(f)
    return rows, summary


def _job(cfg, encoder, threads, first):
    """`run_encoder` in a process of its own (`parallel`), which reads the dataset itself (the
    `first` job says what it read)."""
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.set_num_threads(threads)
    log = lambda line: print(line, flush=True)  # noqa: E731
    return run_encoder(cfg, encoder, prepare(cfg, log=log if first else lambda _: None), log)


def main(cfg, log=print):
    """Trains the encoders (each in a process of its own with `parallel`), then every head at
    every cell of the grid; writes the loss table and exports each cell's models."""
    torch.use_deterministic_algorithms(True, warn_only=True)
    cores = cfg.threads or os.cpu_count() or 1
    os.makedirs(cfg.out, exist_ok=True)
    with open(os.path.join(cfg.out, "config.json"), "w") as f:
        json.dump(dataclasses.asdict(cfg), f, indent=1)
    t0 = time.monotonic()
    results = []
    if cfg.parallel and len(cfg.encoders) > 1 and cores > 1:
        import concurrent.futures
        import multiprocessing

        threads = max(1, cores // len(cfg.encoders))
        log(f"{len(cfg.encoders)} encoders in parallel, {threads} thread(s) each")
        with concurrent.futures.ProcessPoolExecutor(len(cfg.encoders), mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_job, cfg, e, threads, i == 0) for i, e in enumerate(cfg.encoders)]
            results = [f.result() for f in futures]
    else:
        torch.set_num_threads(cores)
        data = prepare(cfg, log)
        results = [run_encoder(cfg, e, data, log) for e in cfg.encoders]
    rows = [r for rs, _ in results for r in rs]
    summary = {k: v for _, s in results for k, v in s.items()}
    write_losses(cfg.out, rows)
    with open(os.path.join(cfg.out, "validation.json"), "w") as f:
        json.dump(summary, f, indent=1)
    log(f"{cfg.out}: {len(summary)} runs in {(time.monotonic() - t0) / 60:.1f} min; losses in {cfg.out}/losses.parquet")
    return summary
