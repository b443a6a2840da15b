//! Training end to end: generated drives (`--script varied`) through the shipped dataset
//! pipeline at 64 x 64, a small configuration of the CPU recipe (`dashflow_train`, installed in
//! the project's training environment by `scripts/setup.sh --train`; both encoders on shuffled
//! frames, then the heads on whole clips of their latents), its exported models scored by the
//! shipped `pipelines/bench_trained.yaml`: the best model must reach the issue's figures on the
//! validation split, and the benchmark must give the training script's own validation MSEs.
//! Then the loss figures, a rerun that resumes from every checkpoint, and the report of several
//! runs scored together.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

use crate::common::{dashflow, ok, root};

/// The training environment's Python, or `None` (with a note) where the set-up has not made
/// it; under CI, whose set-up always makes it, a missing one fails.
fn venv_python() -> Option<PathBuf> {
    let py = root().join(".venv-train/bin/python");
    let works =
        py.is_file() && Command::new(&py).args(["-c", "import torch, onnxruntime"]).status().is_ok_and(|s| s.success());
    let missing = format!("training environment {} (run scripts/setup.sh --train)", py.display());
    crate::common::required(works, &missing).then_some(py)
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

/// The recipe of `scripts/models/cpu_recipe.yaml` at 64 x 64 on fewer frames: narrower
/// encoders, one cell of the heads' grid (110 s of training on 2 cores).
const SMALL: &str = r#"{"encoders": ["frame", "pair"], "channels": [24, 48, 64, 96, 128], "extra": [0, 0, 1, 0, 0],
 "encoder_epochs": ENCODER_EPOCHS, "batch_sizes": [1], "learning_rates": [0.001], "head_epochs": 8, "seed": 3, "threads": 2}"#;
const ENCODER_EPOCHS: usize = 10;

#[test]
fn a_tiny_model_learns_from_generated_drives_and_the_benchmark_agrees() {
    let Some(py) = venv_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (drives, dataset, train, bench) =
        (tmp.path().join("drives"), tmp.path().join("dataset"), tmp.path().join("train"), tmp.path().join("bench"));
    let video = dashflow::synth::VideoSpec { width: 320, height: 180, fps: 30, file_seconds: 60 };
    let cfg = dashflow::synth::SynthConfig {
        drives: 12,
        minutes: 1.5,
        seed: 26,
        video: Some(video),
        script: dashflow::synth::Script::Varied,
        ..Default::default()
    };
    dashflow::synth::generate(&drives, &cfg).unwrap();
    let env = |cmd: &mut Command, out: &Path| {
        cmd.env("DASHFLOW_SYNTH", &drives).env("DASHFLOW_OUT", out).env("DASHFLOW_SIZE", "64");
    };
    let mut cmd = dashflow();
    cmd.arg("run").arg(root().join("pipelines/dataset.yaml"));
    env(&mut cmd, &dataset);
    ok(&mut cmd);
    // The PyTorch `Dataset` of docs/DATASET.md, from the training module: a clip's frames and
    // labels as the dataset holds them.
    let item = ok(Command::new(&py).arg("-c").arg(
        "import sys; from dashflow_train.data import torch_dataset; d = torch_dataset()(sys.argv[1], 'validation', augmented=False); \
         v, l, c = d[0]; print(len(d), tuple(v.shape), str(v.dtype), tuple(l.shape), c)",
    ).arg(&dataset));
    assert!(item.contains("(200, 3, 64, 64) torch.uint8 (200, 5)"), "{item}");
    // The training package's own unit checks, on this dataset.
    ok(Command::new(&py).arg(root().join("tests/py/check_train_units.py")).arg(&dataset));
    let config = tmp.path().join("small.json");
    std::fs::write(&config, SMALL.replace("ENCODER_EPOCHS", &ENCODER_EPOCHS.to_string())).unwrap();
    // The training command on this dataset, configuration and output, before its options.
    let trainer = || {
        let mut cmd = Command::new(&py);
        cmd.arg(root().join("scripts/models/train.py")).arg("--config").arg(&config);
        cmd.arg("--dataset").arg(&dataset).arg("--out").arg(&train);
        cmd
    };
    let started = std::time::Instant::now();
    let log = ok(&mut trainer());
    eprintln!("{log}\ntrained in {:.0} s", started.elapsed().as_secs_f64());
    let last = format!("pair_encoder epoch {ENCODER_EPOCHS}/{ENCODER_EPOCHS}");
    assert!(log.contains(&last) && log.contains("pair_b1_lr1e-3 epoch 8/8"), "a progress line per epoch: {log}");
    let runs = train.join("runs");
    let mut cmd = dashflow();
    cmd.arg("run")
        .arg(root().join("pipelines/bench_trained.yaml"))
        .env("DASHFLOW_FRAME_MODELS", runs.join("frame_b1_lr1e-3/onnx"))
        .env("DASHFLOW_MODELS", runs.join("pair_b1_lr1e-3/onnx"));
    env(&mut cmd, &bench);
    let text = ok(&mut cmd);
    let report = json(&bench.join("metrics/_report.json"));
    let val = &report["splits"]["validation"];
    assert!(val.is_object(), "no validation split scored: {text}");
    // The best of every model, per score.
    let best =
        |key: &str| val.as_object().unwrap().values().filter_map(|m| m[key].as_f64()).fold(f64::NEG_INFINITY, f64::max);
    let (present, yaw, distance) =
        (best("accuracy_lead_present"), best("skill_yaw_rate_dps"), best("skill_lead_distance_m"));
    eprintln!(
        "best on validation: lead present accuracy {present:.3}, yaw rate skill {yaw:.3}, lead distance skill {distance:.3}"
    );
    // The training issue's figures for this test: lead present at least 0.97, yaw rate and lead
    // distance skill at least 0.7 for the best model.
    assert!(present >= 0.97, "lead present accuracy {present}\n{text}");
    assert!(yaw >= 0.7 && distance >= 0.7, "yaw rate skill {yaw}, lead distance skill {distance}\n{text}");
    // The benchmark's validation MSEs are the training script's own, within 1 %.
    for (run, models) in json(&train.join("validation.json")).as_object().unwrap() {
        for (model, scores) in models["models"].as_object().unwrap() {
            for key in ["mse_speed_kmh", "mse_yaw_rate_dps", "mse_lead_distance_m", "mse_lead_rel_speed_kmh"] {
                let (mine, theirs) = (scores[key].as_f64().unwrap(), val[model][key].as_f64().unwrap());
                assert!(
                    (mine - theirs).abs() <= 0.01 * theirs,
                    "{run} {model} {key}: training {mine}, benchmark {theirs}"
                );
                let n = format!("n_{}", &key[4..]);
                assert_eq!(scores[&n], val[model][&n], "{run} {model}: the same frames scored");
            }
        }
    }
    // The validation-loss figures of the paper, from the loss table.
    let figures = tmp.path().join("figures");
    ok(dashflow().arg("stats").arg(&train).arg("--plot").arg(&figures));
    for attribute in ["speed_kmh", "yaw_rate_dps", "lead_present", "lead_distance_m", "lead_rel_speed_kmh"] {
        assert!(figures.join(format!("loss_{attribute}.png")).is_file(), "{attribute}");
    }
    // The same command again: every step resumes from its checkpoint, none trains again.
    let again = ok(trainer().args(["--encoders", "frame", "--no-export"]));
    let resumed = format!("frame encoder: resumed after epoch {ENCODER_EPOCHS}");
    assert!(
        again.contains(&resumed)
            && again.contains("frame_b1_lr1e-3: resumed after epoch 8")
            && !again.contains(" epoch 1/"),
        "{again}"
    );
    // A checkpoint of another configuration is refused, not trained over.
    let other = trainer().args(["--encoders", "frame", "--encoder-lr", "0.01", "--no-export"]).output().unwrap();
    let text = String::from_utf8_lossy(&other.stderr);
    assert!(!other.status.success() && text.contains("a checkpoint of another configuration"), "{text}");
    // Two runs scored together: the paper's layout, a row per run.
    let text = ok(dashflow()
        .arg("bench-report")
        .arg(format!("b1_lr1e-3={}", bench.display()))
        .arg(format!("again={}", bench.display())));
    assert!(text.contains("## speed_kmh skill\n\n| Run | baseline | gru |"), "{text}");
}
