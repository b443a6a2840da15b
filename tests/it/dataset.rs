//! The dataset builder end to end: generated drives (with faults and camera offsets) through
//! align, split, clip and augment, checked against their truth by an independent reader
//! (`tests/py/check_synth_dataset.py`: pyarrow, numpy, cantools); bad drives reported while the
//! rest is built; label-only clips from the real RAV4 log against `numpy.interp`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use crate::common::{dashflow, ok, root, summary, write_pipeline};

/// Three generated 2-minute drives at 640 x 360 with faults (the first drive's second file
/// missing, the last drive's CAN log and last video file cut), made once per test process.
fn fleet() -> &'static Path {
    static FLEET: OnceLock<PathBuf> = OnceLock::new();
    FLEET.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("dashflow-dataset-fleet-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let video = dashflow::synth::VideoSpec { width: 640, height: 360, fps: 30, file_seconds: 30 };
        let cfg = dashflow::synth::SynthConfig {
            drives: 3,
            minutes: 2.0,
            seed: 11,
            faults: true,
            video: Some(video),
            ..Default::default()
        };
        dashflow::synth::generate(&dir, &cfg).unwrap();
        dir
    })
}

/// The shipped pipeline's stages (`pipelines/dataset.yaml`), plus the tables the checks read:
/// every labelled frame without pixels, and the kinematics.
fn test_pipeline(drives: &Path, out: &Path, extra: &str) -> String {
    let shipped = std::fs::read_to_string(root().join("pipelines/dataset.yaml")).unwrap();
    let stages = &shipped[shipped.find("stages:").unwrap()..];
    let stages = stages.replace("${DASHFLOW_SYNTH:-../out/synth}", &drives.display().to_string());
    format!(
        "name: dataset_test\ndrives:\n  path: {d}\n  can: [\"can.csv\", \"can.log\"]\noutput:\n  path: {o}\n{stages}{extra}",
        d = drives.display(),
        o = out.display(),
    ) + "  - id: labelled_cols\n    type: select\n    input: align.frames\n    columns: [source_file, time, can_time, speed_kmh, yaw_rate_dps, lead_present, lead_distance_m, lead_rel_speed_kmh, labelled]\n  - id: labelled_sink\n    type: parquet_sink\n    input: labelled_cols\n    table: labelled\n  - id: kin_sink\n    type: parquet_sink\n    input: decode.kinematics\n    table: kinematics\n"
}

fn python(script: &str, args: &[&Path]) -> String {
    let mut cmd = Command::new("python3");
    cmd.arg(root().join("tests/py").join(script));
    for a in args {
        cmd.arg(a);
    }
    ok(&mut cmd)
}

#[test]
fn generated_drives_become_clips_labelled_with_their_truth() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let p = write_pipeline(tmp.path(), "dataset.yaml", &test_pipeline(fleet(), &out, ""));
    let text = ok(dashflow().arg("run").arg(&p).arg("--workers").arg("2"));
    let s = summary(&out);
    assert!(s["rows"]["clips"].as_i64().unwrap() > 0, "{text}");
    // Every table holds its contract and the row counts of the summary.
    python("check_dataset.py", &[&out, &root().join("schemas")]);
    let report = python("check_synth_dataset.py", &[&out, fleet()]);
    eprintln!("{report}");
    // The missing file and the power cut are reported; the coverage of each drive is in the
    // summary.
    let reasons: Vec<&str> = s["issues"].as_array().unwrap().iter().map(|i| i["reason"].as_str().unwrap()).collect();
    assert!(reasons.contains(&"video_gap") && reasons.contains(&"truncated"), "{reasons:?}");
    assert!(text.contains("coverage:"), "{text}");
    for d in ["drive_000", "drive_001", "drive_002"] {
        assert!(s["coverage"][d]["both_s"].as_f64().unwrap() > 0.0, "{}", s["coverage"]);
    }
}
