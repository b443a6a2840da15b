"""The paper's models in PyTorch, with the architectures of the reference ONNX models of
`scripts/models/make_models.py`:

- `Encoder`: the CNN, in-channels [3, 32, 64, 64, 128, 256], residual blocks [1, 1, 2, 2, 4, 4]
  (each stage's first convolution 3x3 with stride 2, the others 3x3 with an identity shortcut),
  global average pooling to 512 latents per frame. Trained with batch normalisation after each
  convolution (folded into the convolutions by ONNX Runtime at load time).
- Heads over a clip's sequence of latents `[B, T, 512] -> [B, T, 5]`: `baseline` (a per-frame
  MLP 512-256-5), `gru` and `lstm` (2 layers, hidden 512, then linear), `transformer` (2 post-norm
  layers, d 512, 8 heads, feed-forward 1024, sinusoidal positions, then linear).
- `PairModel`: beyond the paper, the two-frame variant: the same encoder over each frame stacked
  with the one before it (6 channels), so that one latent can carry motion, under the same heads;
  one model from clips `[B, T, 3, H, W]` to attributes `[B, T, 5]`.

Every head ends in the labels' units: its last layer's outputs are scaled by the training split's
standard deviation of each label and shifted by its mean (the logit of lead present is neither).
"""

import math

import torch
from torch import nn

LATENT = 512


class Stage(nn.Module):
    def __init__(self, c_in, c_out, blocks):
        super().__init__()
        self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 3, 2, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU())
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False), nn.BatchNorm2d(c_out)) for _ in range(blocks - 1)
        )

    def forward(self, x):
        x = self.down(x)
        for b in self.blocks:
            x = torch.relu(x + b(x))
        return x


class Encoder(nn.Module):
    """Normalised RGB `[N, 3 * frames, H, W]` -> latents `[N, 512]`."""

    def __init__(self, channels=(3, 32, 64, 64, 128, 256), blocks=(1, 1, 2, 2, 4, 4), frames=1):
        super().__init__()
        channels = [3 * frames] + list(channels[1:])
        outs = channels[1:] + [LATENT]
        self.stages = nn.Sequential(*(Stage(a, b, n) for a, b, n in zip(channels, outs, blocks)))

    def forward(self, image):
        return self.stages(image).mean(dim=(2, 3))


class Output(nn.Module):
    """The last layer: a linear map to the five attributes in the labels' units."""

    def __init__(self, width, mean, std):
        super().__init__()
        self.linear = nn.Linear(width, 5)
        self.register_buffer("scale", torch.tensor(std, dtype=torch.float32))
        self.register_buffer("shift", torch.tensor(mean, dtype=torch.float32))

    def forward(self, x):
        return self.linear(x) * self.scale + self.shift


class Baseline(nn.Module):
    def __init__(self, mean, std, hidden=256):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(LATENT, hidden), nn.ReLU())
        self.out = Output(hidden, mean, std)

    def forward(self, latents):
        return self.out(self.mlp(latents))


class Recurrent(nn.Module):
    def __init__(self, kind, mean, std, hidden=512, layers=2):
        super().__init__()
        self.rnn = {"gru": nn.GRU, "lstm": nn.LSTM}[kind](LATENT, hidden, layers, batch_first=True)
        self.out = Output(hidden, mean, std)

    def forward(self, latents):
        return self.out(self.rnn(latents)[0])


def positions(length, d):
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    i = torch.arange(0, d, 2, dtype=torch.float32)[None, :]
    angle = pos / 10000 ** (i / d)
    pe = torch.zeros(length, d)
    pe[:, 0::2], pe[:, 1::2] = torch.sin(angle), torch.cos(angle)
    return pe


class Layer(nn.Module):
    """A post-norm transformer encoder layer, written out (PyTorch's fused fast path does not
    export to ONNX)."""

    def __init__(self, d, heads, ff):
        super().__init__()
        self.heads, self.d = heads, d
        self.scale = 1.0 / math.sqrt(d // heads)
        self.qkv, self.proj = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.ReLU(), nn.Linear(ff, d))
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)

    def forward(self, x):
        b, t = x.shape[0], x.shape[1]
        q, k, v = self.qkv(x).reshape(b, t, 3, self.heads, self.d // self.heads).permute(2, 0, 3, 1, 4).unbind(0)
        att = torch.softmax(q @ k.transpose(-1, -2) * self.scale, dim=-1)
        x = self.norm1(x + self.proj((att @ v).transpose(1, 2).reshape(b, t, self.d)))
        return self.norm2(x + self.ff(x))


class Transformer(nn.Module):
    def __init__(self, mean, std, layers=2, heads=8, ff=1024, max_len=4096):
        super().__init__()
        self.register_buffer("pe", positions(max_len, LATENT))
        self.layers = nn.ModuleList(Layer(LATENT, heads, ff) for _ in range(layers))
        self.out = Output(LATENT, mean, std)

    def forward(self, latents):
        x = latents + self.pe[: latents.shape[1]]
        for layer in self.layers:
            x = layer(x)
        return self.out(x)


HEADS = ["baseline", "gru", "lstm", "transformer"]


def head(kind, mean, std, hidden=512):
    if kind == "baseline":
        return Baseline(mean, std)
    if kind in ("gru", "lstm"):
        return Recurrent(kind, mean, std, hidden)
    if kind == "transformer":
        return Transformer(mean, std)
    raise ValueError(f"unknown head `{kind}` (one of {', '.join(HEADS)})")


def pairs(clips):
    """Clips `[B, T, 3, H, W]` -> `[B * T, 6, H, W]`: each frame after the one before it (the
    first frame after itself)."""
    prev = torch.cat([clips[:, :1], clips[:, :-1]], dim=1)
    b, t, c, h, w = clips.shape
    return torch.cat([prev, clips], dim=2).reshape(b * t, 2 * c, h, w)


class Model(nn.Module):
    """One encoder under several heads, trained together (the losses summed): the benchmark
    pipeline runs one encoder and feeds its latents to every head. `frames` is 1 for the paper's
    per-frame encoder, 2 for the two-frame variant."""

    def __init__(self, heads, mean, std, channels, blocks, hidden=512, frames=1):
        super().__init__()
        self.frames = frames
        self.encoder = Encoder(channels, blocks, frames)
        self.heads = nn.ModuleDict({k: head(k, mean, std, hidden) for k in heads})

    def latents(self, clips):
        b, t = clips.shape[:2]
        x = pairs(clips) if self.frames == 2 else clips.reshape(b * t, *clips.shape[2:])
        return self.encoder(x).reshape(b, t, LATENT)

    def forward(self, clips):
        z = self.latents(clips)
        return {k: h(z) for k, h in self.heads.items()}


class PairModel(nn.Module):
    """For export: the two-frame encoder and one head as one model, clips -> attributes."""

    def __init__(self, model, kind):
        super().__init__()
        self.encoder, self.head = model.encoder, model.heads[kind]

    def forward(self, clips):
        b, t = clips.shape[:2]
        return self.head(self.encoder(pairs(clips)).reshape(b, t, LATENT))
