#!/usr/bin/env python3
"""Checks a benchmark run (pipelines/bench.yaml) with an independent reader and numpy:

    check_bench.py OUT MODELS [FRAMES_TABLE]

- the metrics table's clip rows, and _summary.parquet's split and model rows, and
  _report.json, equal the paper's scores computed here with numpy from the `predictions` and
  `truth` tables (MSE of speed, yaw rate, and, where a lead car is present, lead distance and
  relative speed; accuracy of lead present from the logit and of the relative-speed class);
- with FRAMES_TABLE (the clip frames with pixels): Python onnxruntime, fed the same pixels
  with the pipeline's contract (NCHW, RGB, /255, ImageNet mean and std), gives the same
  latents and per-model predictions as dashflow's `infer` stages.
"""
import json
import os
import sys

import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

MODELS = ["baseline", "gru", "lstm", "transformer"]
METRICS = [
    ("speed_kmh", "mse_speed_kmh"),
    ("yaw_rate_dps", "mse_yaw_rate_dps"),
    ("lead_distance_m", "mse_lead_distance_m"),
    ("lead_rel_speed_kmh", "mse_lead_rel_speed_kmh"),
    ("lead_present", "accuracy_lead_present"),
    ("lead_rel_speed_class", "accuracy_rel_speed_class"),
]


def table(path):
    return ds.dataset(path, format="parquet", partitioning="hive").to_table()


def col(t, name, dtype=float):
    a = t.column(name).to_pylist()
    if dtype is float:
        return np.array([np.nan if v is None else v for v in a], dtype=np.float64)
    return a


def sums(pred, truth, threshold=2.0):
    """(total, n) per metric, numpy over aligned rows of predictions and truth."""
    out = []
    present = np.array([v is True for v in truth["lead_present"]])
    known = np.array([v is not None for v in truth["lead_present"]])
    for label, _ in METRICS[:4]:
        p, l = pred[label], truth[label]
        m = ~np.isnan(p) & ~np.isnan(l)
        if label.startswith("lead_"):
            m &= present
        out.append((float(np.sum((p[m] - l[m]) ** 2)), int(m.sum())))
    z = pred["lead_present_logit"]
    m = known & ~np.isnan(z)
    right = (z > 0) == present
    out.append((float(right[m].sum()), int(m.sum())))
    rel = pred["lead_rel_speed_kmh"]
    cls = np.where(rel < -threshold, "closing", np.where(rel > threshold, "opening", "steady"))
    tc = truth["lead_rel_speed_class"]
    m = np.array([c is not None for c in tc]) & ~np.isnan(rel)
    right = np.array([c == t for c, t in zip(cls, tc)])
    out.append((float(right[m].sum()), int(m.sum())))
    return out


def close(a, b, what):
    if a is None or b is None:
        assert a is None and b is None, f"{what}: {a} vs {b}"
        return
    assert abs(a - b) <= 1e-9 * max(1.0, abs(b)), f"{what}: dashflow {a!r}, numpy {b!r}"


def check_row(row, s, frames, what):
    assert row["frames"] == frames, f"{what}: frames {row['frames']} vs {frames}"
    for (label, column), (total, n) in zip(METRICS, s):
        assert row[f"n_{label}"] == n, f"{what}: n_{label} {row[f'n_{label}']} vs {n}"
        close(row[column], total / n if n else None, f"{what} {column}")


def check_mean_predictor(report, groups, pcols, tcols, splits):
    """The report's mean predictor (the training split's label means, majority classes) and each
    model's skill, recomputed with numpy over the same frames."""
    for m in MODELS:
        train = [t for t, s in zip(groups[("model", m)][1], (splits[t] for t in groups[("model", m)][1])) if s == "train"]
        if not train:
            continue
        pi_all, ti_all = (np.array(x) for x in groups[("model", m)])
        is_train = np.array([splits[t] == "train" for t in ti_all])
        present = np.array([v is True for v in tcols["lead_present"]])
        known = np.array([v is not None for v in tcols["lead_present"]])
        means = {}
        for label, _ in METRICS[:4]:
            l, p = tcols[label][ti_all], pcols[label][pi_all]
            mask = ~np.isnan(l) & ~np.isnan(p) & is_train
            if label.startswith("lead_"):
                mask &= present[ti_all]
            means[label] = float(np.mean(l[mask]))
        k = known[ti_all] & is_train
        majority = bool(present[ti_all][k].mean() > 0.5)
        for split in sorted(set(splits)):
            j = report["splits"][split][m]
            mp = j["mean_predictor"]
            assert mp["from_training_split"] and mp["lead_present"] == majority, (m, split, mp)
            sel = np.array([splits[t] == split for t in ti_all])
            for label, column in METRICS[:4]:
                close(mp[f"mean_{label}"], means[label], f"{m} mean of {label}")
                l, p = tcols[label][ti_all], pcols[label][pi_all]
                mask = ~np.isnan(l) & ~np.isnan(p) & sel
                if label.startswith("lead_"):
                    mask &= present[ti_all]
                if not mask.any():
                    continue
                ref = float(np.mean((l[mask] - means[label]) ** 2))
                assert abs(mp[column] - ref) <= 1e-6 * max(1.0, ref), f"{m} {split} mean predictor {column}: {mp[column]} vs {ref}"
                skill = 1 - float(np.mean((p[mask] - l[mask]) ** 2)) / ref
                assert abs(j[f"skill_{label}"] - skill) <= 1e-6 * max(1.0, abs(skill)), f"{m} {split} skill {label}: {j[f'skill_{label}']} vs {skill}"
    print(f"mean predictor and skills of {len(MODELS)} models equal numpy's")


def check_scores(out):
    truth = table(os.path.join(out, "truth"))
    preds = table(os.path.join(out, "predictions"))
    metrics = table(os.path.join(out, "metrics"))
    key = lambda c, f: (c, f)
    tidx = {key(c, f): i for i, (c, f) in enumerate(zip(truth.column("clip_id").to_pylist(), truth.column("clip_frame").to_pylist()))}
    tcols = {n: col(truth, n) for n in ["speed_kmh", "yaw_rate_dps", "lead_distance_m", "lead_rel_speed_kmh"]}
    tcols["lead_present"] = col(truth, "lead_present", object)
    tcols["lead_rel_speed_class"] = col(truth, "lead_rel_speed_class", object)
    splits = truth.column("split").to_pylist()
    clips = preds.column("clip_id").to_pylist()
    frames = preds.column("clip_frame").to_pylist()
    models = preds.column("model").to_pylist()
    pcols = {n: col(preds, n) for n in ["speed_kmh", "yaw_rate_dps", "lead_present_logit", "lead_distance_m", "lead_rel_speed_kmh"]}
    assert set(models) == set(MODELS), set(models)
    assert len(preds) == len(MODELS) * len(truth), (len(preds), len(truth))
    # Group prediction rows by (model, clip), (model, split), (model,).
    groups = {}
    for i, (m, c, f) in enumerate(zip(models, clips, frames)):
        t = tidx[key(c, f)]
        for g in [("clip", m, c), ("split", m, splits[t]), ("model", m)]:
            groups.setdefault(g, ([], []))
            groups[g][0].append(i)
            groups[g][1].append(t)

    def scores(g):
        pi, ti = (np.array(x) for x in groups[g])
        p = {k: v[pi] for k, v in pcols.items()}
        t = {k: (v[ti] if isinstance(v, np.ndarray) else [v[j] for j in ti]) for k, v in tcols.items()}
        return sums(p, t), len(pi)

    rows = metrics.to_pylist()
    assert all(r["level"] == "clip" for r in rows)
    assert len(rows) == len([g for g in groups if g[0] == "clip"]), len(rows)
    for r in rows:
        s, n = scores(("clip", r["model"], r["clip_id"]))
        check_row(r, s, n, f"clip {r['clip_id']} model {r['model']}")
    summary = pq.read_table(os.path.join(out, "metrics", "_summary.parquet")).to_pylist()
    report = json.load(open(os.path.join(out, "metrics", "_report.json")))
    n_split = 0
    for r in summary:
        g = ("split", r["model"], r["split"]) if r["level"] == "split" else ("model", r["model"])
        s, n = scores(g)
        check_row(r, s, n, f"{r['level']} {r['split']} model {r['model']}")
        j = report["splits"][r["split"] or "all"][r["model"]]
        check_row(j, s, n, f"_report.json {r['split']} {r['model']}")
        n_split += r["level"] == "split"
    assert len(summary) == len([g for g in groups if g[0] in ("split", "model")]), len(summary)
    md = open(os.path.join(out, "metrics", "_report.md")).read()
    assert "| Score | baseline | gru | lstm | transformer |" in md, md
    check_mean_predictor(report, groups, pcols, tcols, splits)
    print(f"scores: {len(rows)} clip rows, {n_split} split rows and {len(summary) - n_split} model rows equal numpy's "
          f"over {len(preds)} predictions of {len(truth)} frames in splits {sorted(set(splits))}")


def check_outputs(out, models_dir, frames_table):
    import onnxruntime as ort

    frames = table(frames_table)
    pixels = frames.column("pixels")
    shape = json.loads(frames.schema.field("pixels").metadata[b"dashflow.shape"])
    x = np.frombuffer(b"".join(pixels.to_pylist()), dtype=np.uint8)
    x = x.reshape(-1, *shape).astype(np.float32).transpose(0, 3, 1, 2) / 255.0
    mean = np.array([0.485, 0.456, 0.406], dtype=np.float32).reshape(1, 3, 1, 1)
    std = np.array([0.229, 0.224, 0.225], dtype=np.float32).reshape(1, 3, 1, 1)
    x = ((x - mean) / std).astype(np.float32)
    enc = ort.InferenceSession(os.path.join(models_dir, "encoder.onnx"), providers=["CPUExecutionProvider"])
    latents = np.concatenate([enc.run(["latent"], {"image": x[i:i + 16]})[0] for i in range(0, len(x), 16)])
    clips = frames.column("clip_id").to_pylist()
    order = frames.column("clip_frame").to_pylist()
    preds = table(os.path.join(out, "predictions"))
    pkey = {(m, c, f): i for i, (m, c, f) in enumerate(zip(preds.column("model").to_pylist(), preds.column("clip_id").to_pylist(), preds.column("clip_frame").to_pylist()))}
    attrs = ["speed_kmh", "yaw_rate_dps", "lead_present_logit", "lead_distance_m", "lead_rel_speed_kmh"]
    pv = np.stack([col(preds, a) for a in attrs], axis=1)
    worst = 0.0
    for model in MODELS:
        head = ort.InferenceSession(os.path.join(models_dir, f"head_{model}.onnx"), providers=["CPUExecutionProvider"])
        for clip in sorted(set(clips)):
            idx = sorted((i for i, c in enumerate(clips) if c == clip), key=lambda i: order[i])
            y = head.run(["attributes"], {"latents": latents[idx][None]})[0][0]
            got = pv[[pkey[(model, clip, order[i])] for i in idx]]
            worst = max(worst, float(np.max(np.abs(got - y) / np.maximum(1.0, np.abs(y)))))
    assert worst < 1e-3, f"dashflow's predictions differ from Python onnxruntime's by {worst:.2e} (relative)"
    print(f"outputs: {len(x)} frames through the encoder and 4 heads in Python onnxruntime match dashflow's predictions "
          f"within {worst:.1e} (relative)")


def main():
    out, models_dir = sys.argv[1], sys.argv[2]
    check_scores(out)
    if len(sys.argv) > 3:
        check_outputs(out, models_dir, sys.argv[3])


if __name__ == "__main__":
    main()
