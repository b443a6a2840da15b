"""Trained models to ONNX, with the contract the benchmark pipeline declares (the reference
models' input and output names, shapes and dtypes): `encoder.onnx` (`image` [N, 3, H, W] ->
`latent` [N, 512]) and `head_<kind>.onnx` (`latents` [B, T, 512] -> `attributes` [B, T, 5]) for
the per-frame encoder; `pair_<kind>.onnx` (`clips` [B, T, 3, H, W] -> `attributes` [B, T, 5])
for the two-frame variant. Opset 17 (IR version 8, which ONNX Runtime 1.31 reads).

Each file is checked as it is written: ONNX Runtime's outputs on real frames of the dataset
equal PyTorch's within `TOLERANCE` of the outputs' scale (max |ort - torch| / max(1, max |torch|)).
"""

import os
import warnings

import numpy as np
import torch

from .models import PairModel

OPSET = 17
TOLERANCE = 1e-4


class ExportError(RuntimeError):
    pass


def _session(path):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])


def _write(module, example, path, inp, out, dims):
    tmp = path + ".tmp"
    # The exporter warns that a GRU or LSTM exported at batch size 1 may not run at another:
    # its initial state is left out, which ONNX Runtime fills with zeros of any batch size (the
    # tests run them at several).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _export(module, example, tmp, inp, out, dims)
    os.replace(tmp, path)


def _export(module, example, tmp, inp, out, dims):
    torch.onnx.export(
        module, (example,), tmp, input_names=[inp], output_names=[out],
        dynamic_axes={inp: dims, out: {k: v for k, v in dims.items() if k < 2}}, opset_version=OPSET, dynamo=False,
    )


def _check(module, example, path, inp):
    with torch.no_grad():
        want = module(example).numpy()
    got = _session(path).run(None, {inp: example.numpy()})[0]
    if got.shape != want.shape:
        raise ExportError(f"{path}: ONNX Runtime gives shape {got.shape}, PyTorch {want.shape}")
    diff = float(np.max(np.abs(got - want)))
    rel = diff / max(1.0, float(np.max(np.abs(want))))
    if not rel <= TOLERANCE:
        raise ExportError(f"{path}: ONNX Runtime differs from PyTorch by {diff:.3g} ({rel:.3g} of the outputs' scale, tolerance {TOLERANCE})")
    return {"file": os.path.basename(path), "input": list(example.shape), "max_abs_diff": diff, "relative": rel}


def export(model, clip, folder):
    """Writes every model of `model` (a trained `models.Model`, put in eval mode) into `folder`
    and checks each against ONNX Runtime on `clip`, a `[1, T, 3, H, W]` float tensor of real,
    normalised frames. Returns the checks, one per file."""
    os.makedirs(folder, exist_ok=True)
    model.eval()
    checks = []
    seq = {0: "B", 1: "T"}
    if model.frames == 1:
        frames = clip[0, :16]
        path = os.path.join(folder, "encoder.onnx")
        _write(model.encoder, frames, path, "image", "latent", {0: "N"})
        checks.append(_check(model.encoder, frames, path, "image"))
        with torch.no_grad():
            latents = model.latents(clip)
        for kind, head in model.heads.items():
            path = os.path.join(folder, f"head_{kind}.onnx")
            _write(head, latents[:, :8], path, "latents", "attributes", seq)
            checks.append(_check(head, latents, path, "latents"))
    else:
        for kind in model.heads:
            pair = PairModel(model, kind).eval()
            path = os.path.join(folder, f"pair_{kind}.onnx")
            _write(pair, clip[:, :4], path, "clips", "attributes", seq)
            checks.append(_check(pair, clip[:, :24], path, "clips"))
    return checks
