//! Clock alignment from the data (`offset: auto`, `dashflow align`): on generated drives of
//! several seeds with offsets across +-2.5 s, the estimates against each drive's true
//! `camera_offset_ns`, and a drive that cruises straight at one speed reported as low confidence.

use std::path::Path;

use crate::common::{dashflow, ok, root, write_pipeline};

/// Generates `drives` drives of `seed` into `fleet`, renamed `s<seed>_drive_NNN`.
fn generate(fleet: &Path, seed: u64, drives: usize, cruise: bool) {
    let tmp = fleet.join(format!(".gen-{seed}"));
    let video = dashflow::synth::VideoSpec { width: 320, height: 192, fps: 10, file_seconds: 30 };
    let cfg = dashflow::synth::SynthConfig {
        drives,
        minutes: 1.5,
        seed,
        video: Some(video),
        script: if cruise { dashflow::synth::Script::Cruise } else { dashflow::synth::Script::Highway },
        ..Default::default()
    };
    for d in dashflow::synth::generate(&tmp, &cfg).unwrap() {
        let name =
            format!("s{seed}{}_{}", if cruise { "_cruise" } else { "" }, d.file_name().unwrap().to_string_lossy());
        std::fs::rename(&d, fleet.join(name)).unwrap();
    }
    std::fs::remove_dir_all(&tmp).unwrap();
}

fn pipeline(fleet: &Path, out: &Path) -> String {
    let dbc = root().join("pipelines/demo/dashflow_demo.dbc");
    format!(
        "drives:\n  path: {f}\n  can: [\"can.csv\", \"can.log\"]\noutput:\n  path: {o}\nstages:\n  - id: read\n    type: can_read\n  - id: decode\n    type: can_decode\n    dbc: {dbc}\n    kinematics:\n      buses: [0]\n      speed_kmh: {{ message: SPEED, signal: SPEED }}\n      yaw_rate_dps: {{ message: KINEMATICS, signal: YAW_RATE }}\n      lead_distance_m: {{ message: DSU_CRUISE, signal: LEAD_DISTANCE }}\n      lead_rel_speed_kmh: {{ message: DSU_CRUISE, signal: REL_SPEED, unit: m/s }}\n      lead_present: {{ message: DSU_CRUISE, signal: LEAD_DISTANCE, no_lead_at_least: 252 }}\n  - id: frames\n    type: video_decode\n  - id: align\n    type: align\n    inputs: {{ frames: frames, kinematics: decode.kinematics }}\n    offset: auto\n  - id: sink\n    type: parquet_sink\n    input: align.frames\n    table: frames\n  - id: alignment\n    type: parquet_sink\n    input: align.alignment\n    table: alignment\n",
        f = fleet.display(),
        o = out.display(),
        dbc = dbc.display()
    )
}

#[test]
fn offsets_are_found_from_the_data_and_doubtful_ones_are_flagged() {
    let tmp = tempfile::tempdir().unwrap();
    let fleet = tmp.path().join("fleet");
    std::fs::create_dir_all(&fleet).unwrap();
    for seed in [3, 17, 29, 41] {
        generate(&fleet, seed, 5, false);
    }
    generate(&fleet, 7, 1, true);
    let p = write_pipeline(tmp.path(), "align.yaml", &pipeline(&fleet, &tmp.path().join("out")));
    let text = ok(dashflow().arg("align").arg(&p).arg("--json"));
    let report: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}: {text}"));
    let rows = report["drives"].as_array().unwrap();
    assert_eq!(rows.len(), 21, "{report}");
    let (mut within, mut moving) = (0, 0);
    let mut table =
        format!("{:<22} {:>9} {:>9} {:>8} {:>10}  applied\n", "drive", "true_s", "est_s", "err_ms", "confidence");
    for r in rows {
        let drive = r["drive"].as_str().unwrap();
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(fleet.join(drive).join("synth.json")).unwrap()).unwrap();
        let truth = meta["camera_offset_ns"].as_i64().unwrap();
        let est = r["estimated_offset_ns"].as_i64();
        let err = est.map(|e| (e - truth) as f64 / 1e6);
        let applied = r["applied_from"].as_str().unwrap();
        table += &format!(
            "{drive:<22} {:>+9.3} {:>9} {:>8} {:>10.2}  {applied}\n",
            truth as f64 / 1e9,
            est.map_or("-".into(), |e| format!("{:+.3}", e as f64 / 1e9)),
            err.map_or("-".into(), |e| format!("{e:+.1}")),
            r["confidence"].as_f64().unwrap()
        );
        if drive.contains("cruise") {
            // Nothing to match: low confidence, no number applied.
            assert_ne!(applied, "estimate", "{table}");
            assert!(r["applied_offset_ns"].is_null(), "{r}");
            continue;
        }
        moving += 1;
        let good = err.is_some_and(|e| e.abs() <= 100.0);
        within += usize::from(good);
        // Every drive outside 100 ms is flagged: its estimate is not applied.
        assert!(good || applied != "estimate", "{drive} is {err:?} ms off and was applied\n{table}");
    }
    eprintln!("{table}");
    assert!(within * 100 >= moving * 95, "{within} of {moving} within 100 ms\n{table}");
    let flagged: Vec<&str> = report["issues"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|i| i["reason"] == "offset_not_found")
        .map(|i| i["drive"].as_str().unwrap())
        .collect();
    assert!(flagged.iter().any(|d| d.contains("cruise")), "{report}");

    // A run takes its offsets as early as it is sure of them (the frames before wait on disk,
    // the rest stream through): what it applied is as close to the truth, and it is what its
    // `alignment` table says.
    ok(dashflow().arg("run").arg(&p));
    let out = tmp.path().join("out/alignment");
    let mut applied = 0;
    for d in std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().path()) {
        let drive = d.file_name().unwrap().to_string_lossy().trim_start_matches("drive=").to_string();
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(fleet.join(&drive).join("synth.json")).unwrap()).unwrap();
        let truth = meta["camera_offset_ns"].as_i64().unwrap();
        let mut rows = 0;
        for f in std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().path()) {
            use arrow::array::{Array, AsArray};
            let r =
                parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(f).unwrap())
                    .unwrap()
                    .build()
                    .unwrap();
            for b in r {
                let b = b.unwrap();
                rows += b.num_rows();
                let from = b.column_by_name("applied_from").unwrap().as_string::<i32>().value(0).to_string();
                let a = b.column_by_name("applied_offset_ns").unwrap().as_primitive::<arrow::datatypes::Int64Type>();
                if from == "estimate" {
                    let err = (a.value(0) - truth).abs();
                    assert!(err <= 100_000_000, "{drive}: the run applied an offset {err} ns off");
                    applied += 1;
                } else {
                    assert!(a.is_null(0), "{drive}: {from}");
                }
            }
        }
        // An offset decided early gave a second row at the drive's end, with no estimate.
        assert_eq!(rows, 1, "{drive}: alignment rows");
    }
    assert!(applied >= 19, "{applied} offsets applied");
}
