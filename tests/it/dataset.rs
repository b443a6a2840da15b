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
    ) + "  - id: labelled_cols\n    type: select\n    input: align.frames\n    columns: [source_file, time, can_time, speed_kmh, yaw_rate_dps, lead_present, lead_distance_m, lead_rel_speed_kmh, labelled, can_covered]\n  - id: labelled_sink\n    type: parquet_sink\n    input: labelled_cols\n    table: labelled\n  - id: kin_sink\n    type: parquet_sink\n    input: decode.kinematics\n    table: kinematics\n"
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
    let lerobot = "  - id: lerobot\n    type: lerobot_export\n    input: augment.frames\n";
    let p = write_pipeline(tmp.path(), "dataset.yaml", &test_pipeline(fleet(), &out, lerobot));
    let text = ok(dashflow().arg("run").arg(&p).arg("--workers").arg("2"));
    // The LeRobot v3.0 export, against the frames and clips it came from.
    let lerobot = python("check_lerobot.py", &[&out]);
    eprintln!("{lerobot}");
    let s = summary(&out);
    assert!(s["rows"]["clips"].as_i64().unwrap() > 0, "{text}");
    // Every table holds its contract and the row counts of the summary.
    python("check_dataset.py", &[&out, &root().join("schemas")]);
    let report = python("check_synth_dataset.py", &[&out, fleet()]);
    eprintln!("{report}");
    // The README's and docs/DATASET.md's Python examples load it.
    let docs = python("run_doc_examples.py", &[&out, &root().join("README.md"), &root().join("docs/DATASET.md")]);
    eprintln!("{docs}");
    // `dashflow stats --plot`: the figures are PNGs, the report's numbers are numpy's.
    let plots = tmp.path().join("plots");
    ok(dashflow().arg("stats").arg(&out).arg("--plot").arg(&plots));
    eprintln!("{}", python("check_stats.py", &[&out, &plots, Path::new("frames")]));
    // The missing file and the power cut are reported; the coverage of each drive is in the
    // summary.
    let reasons: Vec<&str> = s["issues"].as_array().unwrap().iter().map(|i| i["reason"].as_str().unwrap()).collect();
    assert!(reasons.contains(&"video_gap") && reasons.contains(&"truncated_salvaged"), "{reasons:?}");
    assert!(text.contains("coverage:"), "{text}");
    for d in ["drive_000", "drive_001", "drive_002"] {
        assert!(s["coverage"][d]["both_s"].as_f64().unwrap() > 0.0, "{}", s["coverage"]);
    }
}

/// One drive per kind of bad input, and a good one: each is reported by name (a coverage row,
/// a quarantine row) and the good drive is built.
#[test]
fn bad_drives_are_reported_and_the_rest_of_the_fleet_is_built() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    let video = dashflow::synth::VideoSpec { width: 320, height: 192, fps: 10, file_seconds: 30 };
    let cfg =
        dashflow::synth::SynthConfig { drives: 6, minutes: 1.5, seed: 3, video: Some(video), ..Default::default() };
    dashflow::synth::generate(&drives, &cfg).unwrap();
    let files = |d: &str, ext: &str| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(drives.join(d))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == ext))
            .collect();
        v.sort();
        v
    };
    // No CAN; no video.
    for f in files("drive_000", "csv").into_iter().chain(files("drive_000", "log")) {
        std::fs::remove_file(f).unwrap();
    }
    for f in files("drive_001", "mp4") {
        std::fs::remove_file(f).unwrap();
    }
    // A CAN log that covers only the first half of the drive.
    for f in files("drive_002", "csv").into_iter().chain(files("drive_002", "log")) {
        let text = std::fs::read_to_string(&f).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        std::fs::write(&f, lines[..lines.len() / 2].join("\n") + "\n").unwrap();
    }
    // Overlapping video files: the first file again, named 10 s after its start.
    let first = files("drive_003", "mp4").remove(0);
    let name = first.file_name().unwrap().to_string_lossy().into_owned();
    let stamp = chrono_like_plus_10s(&name);
    std::fs::copy(&first, drives.join("drive_003").join(stamp)).unwrap();
    // A camera offset longer than the drive.
    let meta = drives.join("drive_004/synth.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&meta).unwrap()).unwrap();
    v["camera_offset_ns"] = serde_json::json!(600_000_000_000i64);
    std::fs::write(&meta, v.to_string()).unwrap();

    let out = tmp.path().join("out");
    let p = write_pipeline(tmp.path(), "dataset.yaml", &test_pipeline(&drives, &out, ""));
    let text = ok(dashflow().arg("run").arg(&p));
    let s = summary(&out);
    let issues = s["issues"].as_array().unwrap();
    let has = |drive: &str, reason: &str, words: &str| {
        issues
            .iter()
            .any(|i| i["drive"] == drive && i["reason"] == reason && i["message"].as_str().unwrap().contains(words))
    };
    assert!(has("drive_000", "no_can_log_files", ""), "{text}");
    assert!(has("drive_000", "no_overlap", "no usable CAN"), "{text}");
    assert!(has("drive_001", "no_video_files", ""), "{text}");
    assert!(has("drive_001", "no_overlap", "no video frames"), "{text}");
    assert!(has("drive_003", "video_overlap", "cover the same time"), "{text}");
    assert!(has("drive_004", "no_overlap", "do not overlap on the CAN clock with camera offset 600.000 s"), "{text}");
    let cov = &s["coverage"];
    for d in ["drive_000", "drive_001", "drive_002", "drive_003", "drive_004", "drive_005"] {
        assert!(cov[d].is_object(), "no coverage for {d}: {cov}");
    }
    let c = |d: &str, k: &str| cov[d][k].as_f64().unwrap();
    assert_eq!(c("drive_000", "can_s"), 0.0);
    assert_eq!(c("drive_001", "video_s"), 0.0);
    assert!(c("drive_002", "can_s") < 0.6 * c("drive_002", "video_s"), "{cov}");
    assert!(c("drive_002", "both_s") > 0.0, "{cov}");
    assert_eq!(c("drive_004", "both_s"), 0.0);
    // The good drive, and the good part of the half-CAN drive, are built.
    let drives_with_clips = partitions(&out.join("clips"));
    assert!(drives_with_clips.contains("drive_005"), "{drives_with_clips:?}\n{text}");
    python("check_dataset.py", &[&out, &root().join("schemas")]);
}

/// `front_2020-02-03_21-31-13.mp4` -> the same 10 s later.
fn chrono_like_plus_10s(name: &str) -> String {
    let stem = name.strip_prefix("front_").unwrap().strip_suffix(".mp4").unwrap();
    let (date, time) = stem.split_once('_').unwrap();
    let t: Vec<u32> = time.split('-').map(|x| x.parse().unwrap()).collect();
    let secs = t[0] * 3600 + t[1] * 60 + t[2] + 10;
    format!("front_{date}_{:02}-{:02}-{:02}.mp4", secs / 3600, secs / 60 % 60, secs % 60)
}

/// The drives of a table partitioned by split: `split=*/drive=*` folder names.
fn partitions(table: &Path) -> std::collections::BTreeSet<String> {
    let mut out = std::collections::BTreeSet::new();
    for split in std::fs::read_dir(table).unwrap().map(|e| e.unwrap().path()) {
        if split.file_name().unwrap().to_string_lossy().starts_with("split=") {
            for d in std::fs::read_dir(&split).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()) {
                out.insert(d.trim_start_matches("drive=").to_string());
            }
        }
    }
    out
}

/// Label-only clips from the real RAV4 log (CAN alone, `pipelines/rav4_labels.yaml`): every
/// 200 ms label equals `numpy.interp` over a cantools decode within 1e-6, and the 115 s log makes
/// exactly 2 full 40 s windows.
#[test]
fn rav4_labels_every_200_ms_equal_numpy_interp_and_make_two_clips() {
    let Some(data) = crate::common::shared_data() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    ok(dashflow()
        .env("DASHFLOW_DATA", &data)
        .env("DASHFLOW_OUT", &out)
        .arg("run")
        .arg(root().join("pipelines/rav4_labels.yaml")));
    let report = python(
        "check_rav4_labels.py",
        &[&out, &data.join("can/rav4_2020-02-03_following.csv"), &data.join("dbc/strym_toyota_rav4_2019.dbc")],
    );
    assert!(report.contains("2 clips of 40 s"), "{report}");
    python("check_dataset.py", &[&out, &root().join("schemas")]);
}
