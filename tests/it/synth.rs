//! Generated drives: the CAN stage decodes them back to their ground truth, the video stage
//! decodes their files to the expected frames at the expected times, and the same seed writes
//! the same bytes.

use std::collections::HashMap;
use std::path::Path;

use arrow::array::{Array, AsArray};
use arrow::datatypes::{Float64Type, TimestampNanosecondType};
use dashflow::synth::render::Renderer;
use dashflow::synth::{CanFormat, SynthConfig, VideoSpec, generate};

use crate::common::{dashflow, ok, tree, write_pipeline};

fn batches(path: &Path) -> Vec<arrow::record_batch::RecordBatch> {
    let f = std::fs::File::open(path).unwrap();
    parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
        .unwrap()
        .build()
        .unwrap()
        .map(|b| b.unwrap())
        .collect()
}

#[test]
fn can_stage_decodes_generated_drives_to_their_truth() {
    decodes_to_truth(None, CanFormat::Alternate);
}

/// The same through the real RAV4 DBC of the shared data folder, with both log formats per drive.
#[test]
fn real_rav4_dbc_round_trip_with_both_log_formats() {
    let Some(data) = crate::common::shared_data() else { return };
    decodes_to_truth(Some(data.join("dbc/strym_toyota_rav4_2019.dbc")), CanFormat::Both);
}

fn decodes_to_truth(dbc: Option<std::path::PathBuf>, can_format: CanFormat) {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    let cfg = SynthConfig { drives: 2, minutes: 1.0, seed: 6, video: None, dbc, can_format, ..Default::default() };
    generate(&drives, &cfg).unwrap();
    if can_format == CanFormat::Both {
        for d in ["drive_000", "drive_001"] {
            assert!(drives.join(d).join("can.csv").is_file() && drives.join(d).join("can.log").is_file());
        }
    }
    let p = write_pipeline(
        tmp.path(),
        "synth.yaml",
        &format!(
            "drives:\n  path: {d}\noutput:\n  path: {o}\nstages:\n  - id: read\n    type: can_read\n  - id: decode\n    type: can_decode\n    dbc: {d}/dashflow_synth.dbc\n    kinematics:\n      buses: [0]\n      speed_kmh: {{ message: SPEED, signal: SPEED }}\n      yaw_rate_dps: {{ message: KINEMATICS, signal: YAW_RATE }}\n      lead_distance_m: {{ message: DSU_CRUISE, signal: LEAD_DISTANCE }}\n      lead_rel_speed_kmh: {{ message: DSU_CRUISE, signal: REL_SPEED, unit: m/s }}\n      lead_present: {{ message: DSU_CRUISE, signal: LEAD_DISTANCE, no_lead_at_least: 252 }}\n  - id: kin\n    type: parquet_sink\n    input: decode.kinematics\n    table: kinematics\n",
            d = drives.display(),
            o = tmp.path().join("out").display()
        ),
    );
    ok(dashflow().arg("run").arg(&p));
    let mut all_leads = 0;
    for drive in ["drive_000", "drive_001"] {
        let mut truth: HashMap<i64, (f64, f64, Option<f64>, Option<f64>)> = HashMap::new();
        for b in batches(&drives.join(drive).join("ground_truth.parquet")) {
            let t = b.column(0).as_primitive::<TimestampNanosecondType>();
            let f = |i| b.column(i).as_primitive::<Float64Type>().clone();
            let (s, y, d, r) = (f(1), f(2), f(4), f(5));
            for i in 0..b.num_rows() {
                let opt = |a: &arrow::array::Float64Array| (!a.is_null(i)).then(|| a.value(i));
                truth.insert(t.value(i), (s.value(i), y.value(i), opt(&d), opt(&r)));
            }
        }
        let (mut speeds, mut leads) = (0, 0);
        for b in batches(&tmp.path().join(format!("out/kinematics/drive={drive}/part-00000.parquet"))) {
            let t = b.column_by_name("time").unwrap().as_primitive::<TimestampNanosecondType>();
            let col = |n: &str| b.column_by_name(n).unwrap().as_primitive::<Float64Type>().clone();
            let (s, y, d, r) =
                (col("speed_kmh"), col("yaw_rate_dps"), col("lead_distance_m"), col("lead_rel_speed_kmh"));
            let present = b.column_by_name("lead_present").unwrap().as_boolean().clone();
            for i in 0..b.num_rows() {
                let want = truth.get(&t.value(i)).unwrap_or_else(|| panic!("{drive}: no truth at {}", t.value(i)));
                // Within half a quantisation step of each signal's DBC scale.
                if !s.is_null(i) {
                    assert!((s.value(i) - want.0).abs() <= 0.005 + 1e-9, "{drive} speed {} vs {}", s.value(i), want.0);
                    speeds += 1;
                }
                if !y.is_null(i) {
                    assert!((y.value(i) - want.1).abs() <= 0.122 + 1e-9, "{drive} yaw {} vs {}", y.value(i), want.1);
                }
                if !present.is_null(i) {
                    assert_eq!(present.value(i), want.2.is_some(), "{drive} lead presence at {}", t.value(i));
                    if let (Some(wd), Some(wr)) = (want.2, want.3) {
                        assert!((d.value(i) - wd).abs() <= 0.5 + 1e-9, "{drive} distance {} vs {wd}", d.value(i));
                        assert!(
                            (r.value(i) - wr).abs() <= 0.01785 * 3.6 / 2.0 + 1e-9,
                            "{drive} rel {} vs {wr}",
                            r.value(i)
                        );
                        leads += 1;
                    } else {
                        assert!(d.is_null(i) && r.is_null(i));
                    }
                }
            }
        }
        assert!(speeds > 500, "{drive}: {speeds}");
        all_leads += leads;
    }
    // Seed 6 scripts three lead cars in these two minutes.
    assert!(all_leads > 10, "{all_leads}");
}

#[test]
fn same_seed_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg =
        SynthConfig { drives: 2, minutes: 0.5, seed: 11, faults: true, video: Some(small()), ..Default::default() };
    generate(&tmp.path().join("a"), &cfg).unwrap();
    generate(&tmp.path().join("b"), &cfg).unwrap();
    let (a, b) = (tree(&tmp.path().join("a")), tree(&tmp.path().join("b")));
    assert!(a.len() >= 7);
    assert!(a == b);
    generate(&tmp.path().join("c"), &SynthConfig { seed: 12, ..cfg }).unwrap();
    assert!(tree(&tmp.path().join("c")) != a);
}

/// A small, fast video for tests: 320 x 180 at 30 fps in 10 s files.
fn small() -> VideoSpec {
    VideoSpec { width: 320, height: 180, fps: 30, file_seconds: 10 }
}

fn parquet_parts(dir: &Path) -> Vec<arrow::record_batch::RecordBatch> {
    let mut parts: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    parts.sort();
    parts.iter().flat_map(|p| batches(p)).collect()
}

/// The video stage decodes generated files to the frames and times `synth.json` promises: each
/// output row at `k / 5 s` of its file shows (by the frame number burned into its corner)
/// source frame `first_frame + 6 k`, and its absolute time is the file name's start plus that.
/// A missing file leaves a gap, and the power-cut file without its index is salvaged: its
/// frames up to the cut come out with the counters the truth expects, flagged
/// `truncated_salvaged`, and the file has a quarantine row saying how much was recovered.
#[test]
fn video_stage_decodes_generated_files_to_the_expected_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    let cfg =
        SynthConfig { drives: 2, minutes: 0.5, seed: 3, faults: true, video: Some(small()), ..Default::default() };
    generate(&drives, &cfg).unwrap();
    let p = write_pipeline(
        tmp.path(),
        "frames.yaml",
        &format!(
            "drives:\n  path: {}\noutput:\n  path: {}\nstages:\n  - id: frames\n    type: video_decode\n  - id: sink\n    type: parquet_sink\n    table: video_frames\n  - id: can\n    type: can_read\n  - id: can_sink\n    type: parquet_sink\n    input: can\n    table: can_frames\n",
            drives.display(),
            tmp.path().join("out").display()
        ),
    );
    ok(dashflow().arg("run").arg(&p));
    let out = tmp.path().join("out");
    let summary = crate::common::summary(&out);
    // Malformed CAN lines in both drives; the power cut of the last drive ends its CAN log
    // mid-line and its last video before the index; a gap where the first drive's file is missing.
    let issues: Vec<(String, String, String)> = summary["issues"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| {
            let f = i["file"].as_str().unwrap_or("");
            let name = Path::new(f).file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            (name, i["reason"].as_str().unwrap().to_string(), i["message"].as_str().unwrap().to_string())
        })
        .collect();
    assert_eq!(issues.len(), 4, "{summary}");
    // The first drive's missing second file shows as a gap of its length (10 s) before the third.
    let gap = summary["issues"].as_array().unwrap().iter().find(|i| i["reason"] == "video_gap").expect("a gap");
    assert_eq!(gap["drive"], "drive_000", "{gap}");
    assert!(gap["message"].as_str().unwrap().starts_with("no video for 10.0 s"), "{gap}");
    assert!(issues.iter().any(|(f, r, _)| f == "can.csv" && r == "malformed_lines"), "{issues:?}");
    assert!(
        issues.iter().any(|(f, r, m)| f == "can.log" && r == "malformed_lines" && m.contains("last line cut off")),
        "{issues:?}"
    );
    assert!(
        issues
            .iter()
            .any(|(f, r, m)| f.ends_with(".mp4") && r == "truncated_salvaged" && m.contains("s of video salvaged")),
        "{issues:?}"
    );
    let mut checked = 0;
    for drive in ["drive_000", "drive_001"] {
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(drives.join(drive).join("synth.json")).unwrap()).unwrap();
        let files = meta["video"]["files"].as_array().unwrap();
        assert_eq!(files.len(), 3, "{meta}");
        // (file, k) -> (pts, time, counter) from the decoded rows.
        let mut got: HashMap<(String, u64), (i64, i64, Option<u32>)> = HashMap::new();
        for b in parquet_parts(&out.join(format!("video_frames/drive={drive}"))) {
            let file = b.column_by_name("source_file").unwrap().as_string::<i32>().clone();
            let index = b.column_by_name("frame_index").unwrap().as_primitive::<arrow::datatypes::UInt64Type>().clone();
            let pts = b.column_by_name("pts_ns").unwrap().as_primitive::<arrow::datatypes::Int64Type>().clone();
            let time = b.column_by_name("time").unwrap().as_primitive::<TimestampNanosecondType>().clone();
            let pixels = b.column_by_name("pixels").unwrap().as_fixed_size_binary().clone();
            for i in 0..b.num_rows() {
                let rgb = pixels.value(i);
                let name = Path::new(file.value(i)).file_name().unwrap().to_string_lossy().into_owned();
                let counter = Renderer::read_counter(rgb, 256, 256);
                got.insert((name, index.value(i)), (pts.value(i), time.value(i), counter));
            }
        }
        let mut expected_rows = 0;
        for (n, f) in files.iter().enumerate() {
            let name = f["file"].as_str().unwrap();
            let frames = f["frames"].as_u64().unwrap();
            let (first, start) = (f["first_frame"].as_u64().unwrap(), f["start_ns"].as_i64().unwrap());
            let lost = f["missing"].as_bool().unwrap();
            assert_eq!(lost, (drive, n) == ("drive_000", 1), "{drive} {name}");
            assert!(!lost || !got.keys().any(|(g, _)| g == name), "{drive}: rows from the lost file {name}");
            if lost {
                continue;
            }
            // The power cut: the file keeps a third less of its bytes; what is left of its frames
            // comes out (at least half of them), each one the frame the truth expects.
            let cut = (drive, n) == ("drive_001", 2);
            let outputs = if cut {
                let n = got.keys().filter(|(g, _)| g == name).count() as u64;
                assert!(n >= frames.div_ceil(6) / 2 && n < frames.div_ceil(6), "{drive} {name}: {n} frames salvaged");
                n
            } else {
                frames.div_ceil(6)
            };
            // Output k at k * 200 ms shows source frame 6 k (30 fps), while 6 k < frames.
            for k in 0..outputs {
                let (pts, time, counter) =
                    got.get(&(name.to_string(), k)).unwrap_or_else(|| panic!("{drive}: {name} has no frame {k}"));
                assert_eq!(*pts, k as i64 * 200_000_000, "{drive} {name} {k}");
                assert_eq!(*time, start + pts, "{drive} {name} {k}");
                assert_eq!(*counter, Some((first + 6 * k) as u32), "{drive} {name} frame {k}");
                expected_rows += 1;
                checked += 1;
            }
        }
        assert_eq!(got.len(), expected_rows, "{drive}: rows beyond the expected ones");
    }
    assert!(checked > 150, "{checked}");
}
