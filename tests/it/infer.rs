//! Inference and benchmark runs: the reference models (scripts/models/make_models.py, the paper's
//! architectures with seeded weights) give through `ort` what Python onnxruntime gives; the
//! shipped benchmark pipeline's predictions and scores are checked by pyarrow, numpy and
//! Python onnxruntime (`tests/py/check_bench.py`); models that do not fit their contract are
//! refused when the pipeline is validated.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use crate::common::{dashflow, ok, root, summary, tree, write_pipeline};

/// The reference models and their onnxruntime outputs, made once per test process.
pub fn models() -> &'static Path {
    static MODELS: OnceLock<PathBuf> = OnceLock::new();
    MODELS.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("dashflow-models-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        ok(Command::new("python3")
            .arg(root().join("scripts/models/make_models.py"))
            .arg("--out")
            .arg(&dir)
            .arg("--odd")
            .arg("--pairs"));
        dir
    })
}

fn read_f32(path: &Path) -> Vec<f32> {
    std::fs::read(path).unwrap().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}

#[test]
fn ort_gives_what_python_onnxruntime_gives_for_every_reference_model() {
    let dir = models();
    let rt = dashflow::infer::runtime(None).unwrap();
    let mut seen = Vec::new();
    for name in ["encoder", "head_baseline", "head_gru", "head_lstm", "head_transformer"] {
        let desc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(format!("reference/{name}.json"))).unwrap())
                .unwrap();
        let input = &desc["input"];
        let shape: Vec<usize> =
            input["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
        let x = read_f32(&dir.join("reference").join(input["file"].as_str().unwrap()));
        let outputs = desc["outputs"].as_object().unwrap();
        let wanted: Vec<String> = outputs.keys().cloned().collect();
        let mut model =
            dashflow::infer::Model::open(rt, &dir.join(format!("{name}.onnx")), 2, dashflow::infer::Provider::Cpu)
                .unwrap();
        let got = model.run(input["name"].as_str().unwrap(), &shape, x, &wanted).unwrap();
        for (out, (oname, o)) in got.iter().zip(outputs) {
            let want = read_f32(&dir.join("reference").join(o["file"].as_str().unwrap()));
            let want_shape: Vec<usize> =
                o["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
            assert_eq!(out.shape, want_shape, "{name}.{oname}");
            let worst = out.values.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(worst <= 1e-4, "{name}.{oname}: ort differs from Python onnxruntime by {worst:e}");
            seen.push(format!("{name}.{oname} {want_shape:?}: max |ort - onnxruntime| = {worst:.1e}"));
        }
    }
    eprintln!("ONNX Runtime {} from {}:\n  {}", rt.version, rt.path.display(), seen.join("\n  "));
}

/// The shipped benchmark pipeline over `drives`, writing into `out`; `extra` stages appended.
fn bench_pipeline(drives: &Path, out: &Path, extra: &str) -> String {
    let shipped = std::fs::read_to_string(root().join("pipelines/bench.yaml")).unwrap();
    shipped
        .replace("${DASHFLOW_SYNTH:-../out/synth}", &drives.display().to_string())
        .replace("${DASHFLOW_MODELS:-../out/models}", &models().display().to_string())
        .replace("${DASHFLOW_OUT:-../out/bench}", &out.display().to_string())
        .replace("rules_from: events.yaml", &format!("rules_from: {}", root().join("pipelines/events.yaml").display()))
        .replace(
            "fractions: { train: 0.86, validation: 0.14 }",
            "fractions: { train: 0.86, validation: 0.14 }\n    drives: { drive_000: validation, drive_001: train }",
        )
        + extra
}

#[test]
fn the_bench_pipeline_scores_every_model_as_numpy_does_and_predicts_as_onnxruntime_does() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    let video = dashflow::synth::VideoSpec { width: 640, height: 360, fps: 30, file_seconds: 30 };
    let cfg =
        dashflow::synth::SynthConfig { drives: 3, minutes: 1.0, seed: 21, video: Some(video), ..Default::default() };
    dashflow::synth::generate(&drives, &cfg).unwrap();
    let out = tmp.path().join("out");
    // The clip frames with their pixels, for Python onnxruntime to run the models on.
    let frames = "  - id: frames_sink\n    type: parquet_sink\n    input: clip.frames\n    table: clip_frames\n";
    let p = write_pipeline(tmp.path(), "bench.yaml", &bench_pipeline(&drives, &out, frames));
    let text = ok(dashflow().arg("run").arg(&p).arg("--workers").arg("2"));
    let s = summary(&out);
    assert!(s["issues"].as_array().unwrap().is_empty(), "{text}");
    let clips = s["clips"].as_i64().unwrap();
    assert!(clips >= 3, "{text}");
    // The encoder ran once per clip frame, each head once per frame of each clip.
    let cnn = s["inference"]["encoder"]["frames"].as_i64().unwrap();
    assert_eq!(cnn, clips * 200, "{text}");
    for head in ["head_baseline", "head_gru", "head_lstm", "head_transformer"] {
        assert_eq!(s["inference"][head]["frames"].as_i64().unwrap(), cnn, "{head}: {text}");
    }
    assert!(text.contains("| Score | baseline | gru | lstm | transformer |"), "{text}");
    // Events from each model's predictions, scored against those from the labels.
    for model in ["baseline", "gru", "lstm", "transformer"] {
        assert!(text.contains(&format!("## `{model}` against `ground_truth`")), "{text}");
    }
    let mut cmd = Command::new("python3");
    cmd.arg(root().join("tests/py/check_bench.py")).arg(&out).arg(models()).arg(out.join("clip_frames"));
    eprintln!("{}", ok(&mut cmd));
    // `dashflow stats --plot` of the run: label figures from `truth`, and three clips' ground
    // truth against every model's predictions.
    let plots = tmp.path().join("plots");
    ok(dashflow().arg("stats").arg(&out).arg("--plot").arg(&plots).arg("--clips").arg("3"));
    let mut cmd = Command::new("python3");
    cmd.arg(root().join("tests/py/check_stats.py")).arg(&out).arg(&plots).arg("truth").arg("--clips").arg("3");
    eprintln!("{}", ok(&mut cmd));
    // One worker (its session on every core) writes the same bytes as two (one core each).
    let out1 = tmp.path().join("out1");
    let p1 = write_pipeline(tmp.path(), "bench1.yaml", &bench_pipeline(&drives, &out1, ""));
    ok(dashflow().arg("run").arg(&p1).arg("--workers").arg("1"));
    for table in ["predictions", "metrics", "truth", "model_events", "truth_events", "event_matches"] {
        assert!(tree(&out.join(table)) == tree(&out1.join(table)), "{table} differs between 1 and 2 workers");
    }
}

/// `dashflow validate` on the benchmark pipeline with one change; its output, and whether it
/// passed.
fn validate(change: &dyn Fn(String) -> String, env: &[(&str, &str)]) -> (bool, String) {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    std::fs::create_dir_all(&drives).unwrap();
    std::fs::write(drives.join("dashflow_synth.dbc"), dashflow::synth::DEFAULT_DBC).unwrap();
    let text = change(bench_pipeline(&drives, &tmp.path().join("out"), ""));
    let p = write_pipeline(tmp.path(), "bench.yaml", &text);
    let mut cmd = dashflow();
    cmd.arg("validate").arg(&p);
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().unwrap();
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

#[test]
fn models_that_do_not_fit_their_contract_are_refused_at_validate_time_with_what_they_have() {
    let (ok_, text) = validate(&|t| t, &[]);
    assert!(ok_, "the shipped pipeline validates: {text}");
    let has = "has inputs `image` f32 [?, 3, 256, 256]; outputs `latent` f32 [?, 512]";
    let cases: [(&str, &str, &str, Vec<&str>); 7] = [
        ("input name", "name: image", "name: rgb", vec!["the model has no input `rgb`", has]),
        (
            "input shape",
            "layout: NCHW",
            "layout: NHWC",
            vec![
                "layout NHWC of `pixels` makes [?, 256, 256, 3], which input `image` f32 [?, 3, 256, 256] does not take",
                has,
            ],
        ),
        ("frame size", "width: 256", "width: 320", vec!["makes [?, 3, 256, 320]", has]),
        (
            "input dtype",
            "encoder.onnx",
            "odd_uint8.onnx",
            vec!["input `image` u8 [?, 3, 256, 256] is not float32", "odd_uint8.onnx` has inputs `image` u8"],
        ),
        (
            "output name",
            "latent: { column: latent }",
            "embedding: { column: latent }",
            vec!["the model has no output `embedding`", has],
        ),
        (
            "head's feature size",
            "from: latent, layout: BTC",
            "from: latent, layout: NC",
            vec!["layout NC of `latent` makes [?, 512], which input `latents` f32 [?, ?, 512] does not take"],
        ),
        ("missing model", "head_gru.onnx", "head_gru_v2.onnx", vec!["head_gru_v2.onnx` does not exist"]),
    ];
    for (what, from, to, want) in cases {
        let (passed, text) = validate(&|t: String| t.replacen(from, to, 1), &[]);
        assert!(!passed, "{what}: validated: {text}");
        for w in want {
            assert!(text.contains(w), "{what}: no `{w}` in:\n{text}");
        }
        assert!(text.contains("bench.yaml:"), "{what}: the error names the file and line: {text}");
    }
    // No runtime where ORT_DYLIB_PATH points: the error names what was looked for.
    let (passed, text) = validate(&|t| t, &[("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so.1.31.1")]);
    assert!(!passed && text.contains("/nonexistent/libonnxruntime.so.1.31.1 (ORT_DYLIB_PATH): no such file"), "{text}");
}
