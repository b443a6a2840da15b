//! The real RAV4 logs decoded by dashflow against cantools' decodes of the same frames
//! (../shared/data/reference, made by its can_reference.py with cantools 45.1.0).

use std::collections::BTreeMap;
use std::fs::File;

use arrow::array::AsArray;
use arrow::datatypes::{Float64Type, Int64Type, UInt32Type};
use dashflow::can::dbc::Database;
use dashflow::can::reader::{LogFormat, LogReader};
use dashflow::can::{SignalTable, decode, frame_view};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::common::shared_data;

type Groups = BTreeMap<(u32, String), Vec<(i64, f64)>>;

fn reference(path: &std::path::Path) -> Groups {
    let mut g = Groups::new();
    let r = ParquetRecordBatchReaderBuilder::try_new(File::open(path).unwrap()).unwrap().build().unwrap();
    for b in r {
        let b = b.unwrap();
        let time = b.column_by_name("time").unwrap().as_primitive::<Float64Type>();
        let id = b.column_by_name("message_id").unwrap().as_primitive::<Int64Type>();
        let sig = b.column_by_name("signal").unwrap().as_string::<i32>();
        let val = b.column_by_name("value").unwrap().as_primitive::<Float64Type>();
        for i in 0..b.num_rows() {
            g.entry((id.value(i) as u32, sig.value(i).to_string()))
                .or_default()
                .push(((time.value(i) * 1e6).round() as i64, val.value(i)));
        }
    }
    g
}

fn ours(dbc: &Database, log: &std::path::Path) -> Groups {
    let table = SignalTable::new(dbc);
    let mut g = Groups::new();
    let mut r = LogReader::open(log, LogFormat::Auto, 10_000).unwrap();
    while let Some(b) = r.next_batch().unwrap() {
        let view = frame_view(&b);
        let out = table.build(&view, &decode::decode_all(dbc, &view, None));
        let time = out.column(0).as_primitive::<arrow::datatypes::TimestampNanosecondType>();
        let id = out.column(2).as_primitive::<UInt32Type>();
        let sig = out.column(4).as_any_dictionary();
        let names = sig.values().as_string::<i32>();
        let keys = sig.normalized_keys();
        let val = out.column(5).as_primitive::<Float64Type>();
        for (i, &key) in keys.iter().enumerate() {
            g.entry((id.value(i), names.value(key).to_string()))
                .or_default()
                .push(((time.value(i) as f64 / 1e3).round() as i64, val.value(i)));
        }
    }
    assert_eq!(r.report().bad_lines, 0, "{:?}", r.report());
    g
}

#[test]
fn rav4_logs_match_cantools() {
    let Some(data) = shared_data() else { return };
    let dbc = Database::load(&data.join("dbc/strym_toyota_rav4_2019.dbc")).unwrap();
    for name in ["rav4_2020-02-03_following", "rav4_2020-03-02_parked_buffer-header"] {
        let want = reference(&data.join(format!("reference/{name}.cantools.parquet")));
        let got = ours(&dbc, &data.join(format!("can/{name}.csv")));
        // The paper's attributes first, then every other signal cantools decoded.
        for (id, sig) in [(180, "SPEED"), (36, "YAW_RATE"), (869, "LEAD_DISTANCE"), (869, "REL_SPEED")] {
            let (w, g) = (&want[&(id, sig.to_string())], &got[&(id, sig.to_string())]);
            assert_eq!(w.len(), g.len(), "{name} {sig}: row count");
            assert!(!w.is_empty());
        }
        assert_eq!(want.keys().collect::<Vec<_>>(), got.keys().collect::<Vec<_>>(), "{name}: same signals");
        let mut rows = 0;
        for (k, w) in &want {
            // A multiplexed message may define one name under several switch values (TRACK_B_1's
            // CHECKSUM): each frame has it once, but the two layouts come out as two runs.
            let (mut w, mut g) = (w.clone(), got[k].clone());
            w.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
            g.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
            assert_eq!(w.len(), g.len(), "{name} {k:?}: row count");
            for (i, ((wt, wv), (gt, gv))) in w.iter().zip(&g).enumerate() {
                assert!((wt - gt).abs() <= 1, "{name} {k:?} row {i}: time {wt} vs {gt} us");
                assert!((wv - gv).abs() <= 1e-9, "{name} {k:?} row {i}: {wv} vs {gv}");
            }
            rows += w.len();
        }
        assert!(rows > 100_000, "{name}: {rows}");
    }
}

#[test]
fn shipped_rav4_dbc_files_load() {
    let Some(data) = shared_data() else { return };
    for f in std::fs::read_dir(data.join("dbc")).unwrap() {
        let p = f.unwrap().path();
        let db = Database::load(&p).unwrap_or_else(|e| panic!("{e}"));
        assert!(db.messages.len() > 10, "{}", p.display());
    }
}
