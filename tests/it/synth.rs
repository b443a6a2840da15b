//! Generated drives: the CAN stage decodes them back to their ground truth, and the same seed
//! writes the same bytes.

use std::collections::HashMap;
use std::path::Path;

use arrow::array::{Array, AsArray};
use arrow::datatypes::{Float64Type, TimestampNanosecondType};
use dashflow::synth::{SynthConfig, generate};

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
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    generate(&drives, &SynthConfig { drives: 2, minutes: 1.0, seed: 5, dbc: None, faults: false }).unwrap();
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
    // Seed 5 scripts a lead car in these two minutes.
    assert!(all_leads > 10, "{all_leads}");
}

#[test]
fn same_seed_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = SynthConfig { drives: 2, minutes: 0.5, seed: 11, dbc: None, faults: true };
    generate(&tmp.path().join("a"), &cfg).unwrap();
    generate(&tmp.path().join("b"), &cfg).unwrap();
    let (a, b) = (tree(&tmp.path().join("a")), tree(&tmp.path().join("b")));
    assert!(a.len() >= 7);
    assert!(a == b);
    generate(&tmp.path().join("c"), &SynthConfig { seed: 12, ..cfg }).unwrap();
    assert!(tree(&tmp.path().join("c")) != a);
}
