"""The models in PyTorch, with the contract of the benchmark pipeline's ONNX files:

- Encoders, normalised RGB `[N, 3 * frames, H, W]` -> latents `[N, 512]`:
  - `PlainEncoder`, the CPU recipe's: per stage a 3x3 convolution with stride 2, batch
    normalisation and ReLU (and `extra` 3x3 convolutions at stride 1 in the last stages), then
    the feature map flattened, not averaged, into a linear layer to the 512 latents. Where a
    thing is in the picture is what lead distance and yaw rate are read from; global average
    pooling throws that away.
  - `PaperEncoder`, the paper's CNN: in-channels [3, 32, 64, 64, 128, 256], residual blocks
    [1, 1, 2, 2, 4, 4], global average pooling to 512 latents (the reference models of
    `scripts/models/make_models.py`).
  `frames` is 1 for a frame on its own, 2 for the pair encoder (beyond the paper): each frame
  stacked after the one before it (6 channels), so that one latent can carry motion.
- Heads over a clip's latents `[B, T, 512] -> [B, T, labels]`, each starting with a layer
  normalisation of the latents: `baseline` (a per-frame MLP), `gru` and `lstm` (2 layers),
  `transformer` (2 pre-norm layers over the latents projected to `width`, sinusoidal positions
  covering `max_len` frames).

Every head ends in the labels' units: its last layer's outputs are scaled by the training split's
standard deviation of each label and shifted by its mean (a binary label's logit is neither).
"""

import math

import torch
from torch import nn

LATENT = 512


def conv(c_in, c_out, stride):
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU())


class PlainEncoder(nn.Module):
    """The CPU recipe's encoder for frames of `shape` (H, W)."""

    def __init__(self, shape, channels=(32, 64, 96, 128, 160), extra=(0, 0, 1, 1, 0), frames=1, dropout=0.2):
        super().__init__()
        layers, c_in = [], 3 * frames
        h, w = shape
        for c, n in zip(channels, list(extra) + [0] * (len(channels) - len(extra))):
            layers.append(conv(c_in, c, 2))
            layers += [conv(c, c, 1) for _ in range(n)]
            c_in, h, w = c, (h + 1) // 2, (w + 1) // 2
        self.features = nn.Sequential(*layers)
        self.latent = nn.Sequential(nn.Flatten(), nn.Dropout(dropout), nn.Linear(c_in * h * w, LATENT), nn.ReLU())

    def forward(self, image):
        return self.latent(self.features(image))


class Stage(nn.Module):
    def __init__(self, c_in, c_out, blocks):
        super().__init__()
        self.down = conv(c_in, c_out, 2)
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False), nn.BatchNorm2d(c_out)) for _ in range(blocks - 1)
        )

    def forward(self, x):
        x = self.down(x)
        for b in self.blocks:
            x = torch.relu(x + b(x))
        return x


class PaperEncoder(nn.Module):
    """The paper's CNN."""

    def __init__(self, channels=(3, 32, 64, 64, 128, 256), blocks=(1, 1, 2, 2, 4, 4), frames=1):
        super().__init__()
        channels = [3 * frames] + list(channels[1:])
        outs = channels[1:] + [LATENT]
        self.stages = nn.Sequential(*(Stage(a, b, n) for a, b, n in zip(channels, outs, blocks)))

    def forward(self, image):
        return self.stages(image).mean(dim=(2, 3))


class Output(nn.Module):
    """The last layer: a linear map to the labels, in their units."""

    def __init__(self, width, mean, std):
        super().__init__()
        self.linear = nn.Linear(width, len(mean))
        self.register_buffer("scale", torch.tensor(std, dtype=torch.float32))
        self.register_buffer("shift", torch.tensor(mean, dtype=torch.float32))

    def forward(self, x):
        return self.linear(x) * self.scale + self.shift


class Baseline(nn.Module):
    def __init__(self, mean, std, hidden=256, dropout=0.0):
        super().__init__()
        self.mlp = nn.Sequential(nn.LayerNorm(LATENT), nn.Dropout(dropout), nn.Linear(LATENT, hidden), nn.ReLU())
        self.out = Output(hidden, mean, std)

    def forward(self, latents):
        return self.out(self.mlp(latents))


class Recurrent(nn.Module):
    def __init__(self, kind, mean, std, hidden=512, layers=2):
        super().__init__()
        self.norm = nn.LayerNorm(LATENT)
        self.rnn = {"gru": nn.GRU, "lstm": nn.LSTM}[kind](LATENT, hidden, layers, batch_first=True)
        self.out = Output(hidden, mean, std)

    def forward(self, latents):
        return self.out(self.rnn(self.norm(latents))[0])


def positions(length, d):
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    i = torch.arange(0, d, 2, dtype=torch.float32)[None, :]
    angle = pos / 10000 ** (i / d)
    pe = torch.zeros(length, d)
    pe[:, 0::2], pe[:, 1::2] = torch.sin(angle), torch.cos(angle)
    return pe


class Layer(nn.Module):
    """A pre-norm transformer encoder layer, written out (PyTorch's fused fast path does not
    export to ONNX); pre-norm trains at 1e-3 without a warm-up, where post-norm diverges."""

    def __init__(self, d, heads, ff):
        super().__init__()
        self.heads, self.d = heads, d
        self.scale = 1.0 / math.sqrt(d // heads)
        self.qkv, self.proj = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.ReLU(), nn.Linear(ff, d))
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)

    def forward(self, x):
        b, t = x.shape[0], x.shape[1]
        q, k, v = self.qkv(self.norm1(x)).reshape(b, t, 3, self.heads, self.d // self.heads).permute(2, 0, 3, 1, 4).unbind(0)
        att = torch.softmax(q @ k.transpose(-1, -2) * self.scale, dim=-1)
        x = x + self.proj((att @ v).transpose(1, 2).reshape(b, t, self.d))
        return x + self.ff(self.norm2(x))


class Transformer(nn.Module):
    def __init__(self, mean, std, width=512, layers=2, heads=8, max_len=4096):
        super().__init__()
        self.norm = nn.LayerNorm(LATENT)
        self.embed = nn.Linear(LATENT, width)
        self.register_buffer("pe", positions(max_len, width))
        self.layers = nn.ModuleList(Layer(width, heads, 2 * width) for _ in range(layers))
        self.final = nn.LayerNorm(width)
        self.out = Output(width, mean, std)

    def forward(self, latents):
        x = self.embed(self.norm(latents)) + self.pe[: latents.shape[1]]
        for layer in self.layers:
            x = layer(x)
        return self.out(self.final(x))


HEADS = ["baseline", "gru", "lstm", "transformer"]


def head(kind, mean, std, hidden=512, width=512):
    if kind == "baseline":
        return Baseline(mean, std)
    if kind in ("gru", "lstm"):
        return Recurrent(kind, mean, std, hidden)
    if kind == "transformer":
        return Transformer(mean, std, width, heads=8 if width >= 256 else 4)
    raise ValueError(f"unknown head `{kind}` (one of {', '.join(HEADS)})")


def pairs(clips):
    """Clips `[B, T, 3, H, W]` -> `[B * T, 6, H, W]`: each frame after the one before it (the
    first frame after itself)."""
    prev = torch.cat([clips[:, :1], clips[:, :-1]], dim=1)
    b, t, c, h, w = clips.shape
    return torch.cat([prev, clips], dim=2).reshape(b * t, 2 * c, h, w)


class Model(nn.Module):
    """An encoder under its heads: the benchmark pipeline runs one encoder and feeds its latents
    to every head. `frames` is the encoder's (1 or 2)."""

    def __init__(self, encoder, heads, frames):
        super().__init__()
        self.frames = frames
        self.encoder = encoder
        self.heads = nn.ModuleDict(heads)

    def latents(self, clips):
        b, t = clips.shape[:2]
        x = pairs(clips) if self.frames == 2 else clips.reshape(b * t, *clips.shape[2:])
        return self.encoder(x).reshape(b, t, LATENT)

    def forward(self, clips):
        z = self.latents(clips)
        return {k: h(z) for k, h in self.heads.items()}


class PairModel(nn.Module):
    """For export: the pair encoder and one head as one model, clips -> attributes."""

    def __init__(self, model, kind):
        super().__init__()
        self.encoder, self.head = model.encoder, model.heads[kind]

    def forward(self, clips):
        b, t = clips.shape[:2]
        return self.head(self.encoder(pairs(clips)).reshape(b, t, LATENT))
