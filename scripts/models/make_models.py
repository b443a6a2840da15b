#!/usr/bin/env python3
"""Writes dashflow's reference ONNX models, following the paper's architectures, with seeded
random weights (they are NOT trained: their predictions mean nothing; they exist so the
inference stage, the benchmark tables and the throughput comparison run on models of the
paper's shape and cost), and the outputs Python onnxruntime gives on seeded inputs, which the
tests compare dashflow's `ort` outputs against.

    scripts/models/make_models.py --out models/ [--no-reference]

Writes into OUT:
  encoder.onnx           image [N, 3, 256, 256] float32 (RGB, normalised) -> latent [N, 512]:
                         the paper's CNN, in-channels [3, 32, 64, 64, 128, 256], blocks
                         [1, 1, 2, 2, 4, 4] (14 convolutions), each stage's first convolution
                         3x3 stride 2, the others 3x3 with a ResNet identity shortcut,
                         global average pooling to 512.
  head_baseline.onnx     latents [B, T, 512] -> attributes [B, T, 5]: per-frame MLP, 2 layers.
  head_gru.onnx          the same through a 2-layer GRU, hidden 512.
  head_lstm.onnx         the same through a 2-layer LSTM, hidden 512.
  head_transformer.onnx  the same through a 2-layer transformer encoder (d 512, 8 heads,
                         feed-forward 1024, sinusoidal positions, post-norm as PyTorch's).
  odd_uint8.onnx         (--odd) takes uint8: for the tests of the contract checks.
  pair_*.onnx            (--pairs) stand-ins with the contract of the two-frame models that
                         scripts/models/train.py exports (clips [B, T, 3, H, W] -> attributes
                         [B, T, 5]; each frame's channel means through a random linear map), so
                         that pipelines/bench_trained.yaml validates without a trained model.
  tiny_*.onnx            (--fixtures, alone) the unit tests' models, committed
                         in tests/fixtures/models.
  reference/             per model: the seeded input and onnxruntime's outputs as raw
                         little-endian float32, described by reference/<model>.json.

The five attributes, in order: speed_kmh, yaw_rate_dps, lead_present (a logit),
lead_distance_m, lead_rel_speed_kmh. Models use ONNX IR version 10, opset 17 (onnxruntime 1.31
reads up to IR 13).
"""

import argparse
import json
import os

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

IR_VERSION = 10
OPSET = 17
LATENT = 512
ATTRIBUTES = ["speed_kmh", "yaw_rate_dps", "lead_present", "lead_distance_m", "lead_rel_speed_kmh"]
# Output biases: a random model's predictions near plausible values instead of around zero.
ATTRIBUTE_BIAS = [60.0, 0.0, 0.0, 40.0, 0.0]


class Graph:
    """Collects nodes and seeded initialisers."""

    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)
        self.nodes, self.inits, self.n = [], [], 0

    def name(self, base):
        self.n += 1
        return f"{base}_{self.n}"

    def const(self, base, value):
        name = self.name(base)
        self.inits.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    def weight(self, base, shape, fan_in, gain=2.0):
        return self.const(base, (self.rng.standard_normal(shape) * np.sqrt(gain / fan_in)).astype(np.float32))

    def op(self, op_type, inputs, outputs=1, **attrs):
        outs = [self.name(op_type.lower()) for _ in range(outputs)]
        self.nodes.append(helper.make_node(op_type, inputs, outs, **attrs))
        return outs[0] if outputs == 1 else outs

    def linear(self, x, n_in, n_out, gain=2.0, bias=None):
        w = self.weight("w", (n_in, n_out), n_in, gain)
        b = self.const("b", np.asarray(bias if bias is not None else np.zeros(n_out), dtype=np.float32))
        return self.op("Add", [self.op("MatMul", [x, w]), b])

    def model(self, inputs, outputs, name):
        graph = helper.make_graph(self.nodes, name, inputs, outputs, self.inits)
        m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="dashflow")
        m.ir_version = IR_VERSION
        onnx.checker.check_model(m)
        return m


def encoder(seed=1):
    g = Graph(seed)
    channels, blocks = [3, 32, 64, 64, 128, 256], [1, 1, 2, 2, 4, 4]
    x = "image"
    for stage, (c_in, n) in enumerate(zip(channels, blocks)):
        c_out = channels[stage + 1] if stage + 1 < len(channels) else LATENT
        for block in range(n):
            c = c_in if block == 0 else c_out
            w = g.weight("conv_w", (c_out, c, 3, 3), c * 9, gain=2.0 if block == 0 else 0.5)
            b = g.const("conv_b", np.zeros(c_out, dtype=np.float32))
            stride = 2 if block == 0 else 1
            y = g.op("Conv", [x, w, b], kernel_shape=[3, 3], pads=[1, 1, 1, 1], strides=[stride, stride])
            # The first convolution of a stage changes the shape; the others add their input back.
            x = g.op("Relu", [y if block == 0 else g.op("Add", [x, y])])
    pooled = g.op("GlobalAveragePool", [x])
    g.nodes.append(helper.make_node("Flatten", [pooled], ["latent"], axis=1))
    return g.model(
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, 256, 256])],
        [helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["N", LATENT])],
        "encoder",
    )


def head_io():
    return (
        [helper.make_tensor_value_info("latents", TensorProto.FLOAT, ["B", "T", LATENT])],
        [helper.make_tensor_value_info("attributes", TensorProto.FLOAT, ["B", "T", len(ATTRIBUTES)])],
    )


def finish_head(g, x, width, name):
    y = g.linear(x, width, len(ATTRIBUTES), gain=1.0, bias=ATTRIBUTE_BIAS)
    g.nodes.append(helper.make_node("Identity", [y], ["attributes"]))
    return g.model(*head_io(), name)


def head_baseline(seed=2):
    g = Graph(seed)
    h = g.op("Relu", [g.linear("latents", LATENT, 256)])
    return finish_head(g, h, 256, "head_baseline")


def head_rnn(kind, seed):
    g = Graph(seed)
    gates = {"GRU": 3, "LSTM": 4}[kind]
    x = g.op("Transpose", ["latents"], perm=[1, 0, 2])  # [T, B, 512]: ONNX's default RNN layout
    for _layer in range(2):
        w = g.weight("w", (1, gates * LATENT, LATENT), LATENT, gain=1.0)
        r = g.weight("r", (1, gates * LATENT, LATENT), LATENT, gain=1.0)
        b = g.const("b", np.zeros((1, 2 * gates * LATENT), dtype=np.float32))
        attrs = {"hidden_size": LATENT}
        if kind == "GRU":
            attrs["linear_before_reset"] = 1  # as PyTorch's nn.GRU
        y = g.op(kind, [x, w, r, b], **attrs)  # [T, 1, B, H]
        x = g.op("Squeeze", [y, g.const("axes", np.array([1], dtype=np.int64))])
    h = g.op("Transpose", [x], perm=[1, 0, 2])
    return finish_head(g, h, LATENT, f"head_{kind.lower()}")


def positions(length, d):
    pos = np.arange(length)[:, None]
    i = np.arange(0, d, 2)[None, :]
    pe = np.zeros((length, d), dtype=np.float32)
    pe[:, 0::2] = np.sin(pos / 10000 ** (i / d))
    pe[:, 1::2] = np.cos(pos / 10000 ** (i / d))
    return pe


def layer_norm(g, x):
    scale = g.const("ln_scale", np.ones(LATENT, dtype=np.float32))
    bias = g.const("ln_bias", np.zeros(LATENT, dtype=np.float32))
    return g.op("LayerNormalization", [x, scale, bias], axis=-1, epsilon=1e-5)


def attention(g, x, heads=8):
    d = LATENT // heads
    split = g.const("shape", np.array([0, 0, heads, d], dtype=np.int64))

    def project(perm):
        return g.op("Transpose", [g.op("Reshape", [g.linear(x, LATENT, LATENT, gain=1.0), split])], perm=perm)

    q, k, v = project([0, 2, 1, 3]), project([0, 2, 3, 1]), project([0, 2, 1, 3])
    scores = g.op("Mul", [g.op("MatMul", [q, k]), g.const("scale", np.array(1 / np.sqrt(d), dtype=np.float32))])
    ctx = g.op("MatMul", [g.op("Softmax", [scores], axis=-1), v])
    merged = g.op("Reshape", [g.op("Transpose", [ctx], perm=[0, 2, 1, 3]), g.const("shape", np.array([0, 0, LATENT], dtype=np.int64))])
    return g.linear(merged, LATENT, LATENT, gain=1.0)


def head_transformer(seed=5, max_len=4096, ff=1024):
    g = Graph(seed)
    t = g.op("Gather", [g.op("Shape", ["latents"]), g.const("idx", np.array([1], dtype=np.int64))])
    pe = g.op("Slice", [g.const("pe", positions(max_len, LATENT)), g.const("start", np.array([0], dtype=np.int64)), t, g.const("axis", np.array([0], dtype=np.int64))])
    x = g.op("Add", ["latents", pe])
    for _layer in range(2):
        x = layer_norm(g, g.op("Add", [x, attention(g, x)]))
        hidden = g.op("Relu", [g.linear(x, LATENT, ff)])
        x = layer_norm(g, g.op("Add", [x, g.linear(hidden, ff, LATENT, gain=1.0)]))
    return finish_head(g, x, LATENT, "head_transformer")


def odd_uint8(seed=9):
    """For the tests of the contract checks: an image model that takes bytes, not floats."""
    g = Graph(seed)
    x = g.op("Cast", ["image"], to=TensorProto.FLOAT)
    g.nodes.append(helper.make_node("ReduceMean", [x], ["latent"], axes=[2, 3], keepdims=0))
    return g.model(
        [helper.make_tensor_value_info("image", TensorProto.UINT8, ["N", 3, 256, 256])],
        [helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["N", 3])],
        "odd_uint8",
    )


def tiny_mean():
    """Unit-test fixture: image [N, 3, H, W] -> mean [N, 3] (each channel's mean)."""
    g = Graph(0)
    g.nodes.append(helper.make_node("ReduceMean", ["image"], ["mean"], axes=[2, 3], keepdims=0))
    return g.model(
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, "H", "W"])],
        [helper.make_tensor_value_info("mean", TensorProto.FLOAT, ["N", 3])],
        "tiny_mean",
    )


def tiny_cumsum():
    """Unit-test fixture: latents [B, T, 2] -> running sum over T [B, T, 2]."""
    g = Graph(0)
    g.nodes.append(helper.make_node("CumSum", ["latents", g.const("axis", np.array(1, dtype=np.int64))], ["sums"]))
    return g.model(
        [helper.make_tensor_value_info("latents", TensorProto.FLOAT, ["B", "T", 2])],
        [helper.make_tensor_value_info("sums", TensorProto.FLOAT, ["B", "T", 2])],
        "tiny_cumsum",
    )


def tiny_fixed_t():
    """Unit-test fixture: tiny_cumsum over clips of exactly 4 frames (another length fails)."""
    g = Graph(0)
    g.nodes.append(helper.make_node("CumSum", ["latents", g.const("axis", np.array(1, dtype=np.int64))], ["sums"]))
    return g.model(
        [helper.make_tensor_value_info("latents", TensorProto.FLOAT, ["B", 4, 2])],
        [helper.make_tensor_value_info("sums", TensorProto.FLOAT, ["B", 4, 2])],
        "tiny_fixed_t",
    )


def tiny_clip_mean():
    """Unit-test fixture: clips [B, T, 3, H, W] -> each frame's channel means [B, T, 3]."""
    g = Graph(0)
    g.nodes.append(helper.make_node("ReduceMean", ["clips"], ["means"], axes=[3, 4], keepdims=0))
    return g.model(
        [helper.make_tensor_value_info("clips", TensorProto.FLOAT, ["B", "T", 3, "H", "W"])],
        [helper.make_tensor_value_info("means", TensorProto.FLOAT, ["B", "T", 3])],
        "tiny_clip_mean",
    )


def pair_stand_in(seed):
    """clips [B, T, 3, H, W] -> attributes [B, T, 5]: each frame's channel means, linearly."""
    g = Graph(seed)
    means = g.op("ReduceMean", ["clips"], axes=[3, 4], keepdims=0)
    y = g.linear(means, 3, len(ATTRIBUTES), gain=1.0, bias=ATTRIBUTE_BIAS)
    g.nodes.append(helper.make_node("Identity", [y], ["attributes"]))
    return g.model(
        [helper.make_tensor_value_info("clips", TensorProto.FLOAT, ["B", "T", 3, "H", "W"])],
        [helper.make_tensor_value_info("attributes", TensorProto.FLOAT, ["B", "T", len(ATTRIBUTES)])],
        "pair_stand_in",
    )


MODELS = {
    "encoder": encoder,
    "head_baseline": head_baseline,
    "head_gru": lambda: head_rnn("GRU", 3),
    "head_lstm": lambda: head_rnn("LSTM", 4),
    "head_transformer": head_transformer,
}


def reference(out, name, path):
    """Seeded input, onnxruntime's outputs (one intra-op thread), as raw float32 files."""
    import onnxruntime as ort

    rng = np.random.default_rng(100)
    if name == "encoder":
        x = rng.standard_normal((3, 3, 256, 256)).astype(np.float32)
        feed = "image"
    else:
        x = rng.standard_normal((2, 50, LATENT)).astype(np.float32)
        feed = "latents"
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
    outputs = sess.run(None, {feed: x})
    ref = os.path.join(out, "reference")
    os.makedirs(ref, exist_ok=True)
    desc = {"model": os.path.basename(path), "input": {"name": feed, "shape": list(x.shape), "file": f"{name}.input.f32"}, "outputs": {}}
    x.astype("<f4").tofile(os.path.join(ref, f"{name}.input.f32"))
    for meta, y in zip(sess.get_outputs(), outputs):
        f = f"{name}.{meta.name}.f32"
        np.asarray(y, dtype="<f4").tofile(os.path.join(ref, f))
        desc["outputs"][meta.name] = {"shape": list(y.shape), "file": f}
    with open(os.path.join(ref, f"{name}.json"), "w") as fh:
        json.dump(desc, fh, indent=1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--no-reference", action="store_true", help="models only, no onnxruntime outputs")
    ap.add_argument("--odd", action="store_true", help="also odd_uint8.onnx, for the tests of the contract checks")
    ap.add_argument("--pairs", action="store_true", help="also pair_*.onnx, stand-ins of the two-frame models")
    ap.add_argument("--fixtures", action="store_true", help="only the unit tests' tiny models (tests/fixtures/models)")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    if args.fixtures:
        for name, make in [("tiny_mean", tiny_mean), ("tiny_cumsum", tiny_cumsum), ("tiny_clip_mean", tiny_clip_mean), ("tiny_fixed_t", tiny_fixed_t)]:
            onnx.save(make(), os.path.join(args.out, f"{name}.onnx"))
        return
    for name, make in MODELS.items():
        path = os.path.join(args.out, f"{name}.onnx")
        tmp = path + ".tmp"
        onnx.save(make(), tmp)
        os.replace(tmp, path)
        if not args.no_reference:
            reference(args.out, name, path)
        print(f"{path}: {os.path.getsize(path) / 1e6:.1f} MB")
    if args.odd:
        onnx.save(odd_uint8(), os.path.join(args.out, "odd_uint8.onnx"))
    if args.pairs:
        for k, head in enumerate(["baseline", "gru", "lstm", "transformer"]):
            onnx.save(pair_stand_in(20 + k), os.path.join(args.out, f"pair_{head}.onnx"))


if __name__ == "__main__":
    main()
