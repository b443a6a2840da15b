//! CAN decoding throughput (frames/s) on one core: parsing a strym CSV, decoding a frame batch
//! through a DBC, and both together. Inputs: the demo drive (generated, fixed seed, in the
//! repository) and, where ../shared/data exists, the real RAV4 log.
#![allow(missing_docs)] // criterion_group! generates undocumented items

use std::hint::black_box;
use std::path::{Path, PathBuf};

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use dashflow::can::dbc::Database;
use dashflow::can::reader::{LogFormat, LogReader};
use dashflow::can::{SignalTable, decode, frame_view};

fn read_all(log: &Path) -> Vec<arrow::record_batch::RecordBatch> {
    let mut r = LogReader::open(log, LogFormat::Auto, dashflow::stages::can_read::DEFAULT_BATCH_ROWS).expect("log");
    let mut out = Vec::new();
    while let Some(b) = r.next_batch().expect("batch") {
        out.push(b);
    }
    out
}

fn inputs() -> Vec<(&'static str, PathBuf, PathBuf)> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let mut v = vec![(
        "demo",
        root.join("pipelines/demo/dashflow_demo.dbc"),
        root.join("pipelines/demo/drives/drive_a/can.csv"),
    )];
    let shared = root.join("../shared/data");
    if shared.is_dir() {
        v.push((
            "rav4",
            shared.join("dbc/strym_toyota_rav4_2019.dbc"),
            shared.join("can/rav4_2020-02-03_following.csv"),
        ));
    }
    v
}

fn bench(c: &mut Criterion) {
    for (name, dbc, log) in inputs() {
        let db = Database::load(&dbc).expect("dbc");
        let table = SignalTable::new(&db);
        let batches = read_all(&log);
        let frames: usize = batches.iter().map(|b| b.num_rows()).sum();
        let mut g = c.benchmark_group(format!("can/{name}"));
        g.throughput(Throughput::Elements(frames as u64));
        g.bench_function("parse_csv", |b| b.iter(|| black_box(read_all(&log))));
        g.bench_function("decode", |b| {
            b.iter(|| {
                for batch in &batches {
                    let view = frame_view(batch);
                    black_box(table.build(&view, &decode::decode_all(&db, &view, None)));
                }
            })
        });
        g.bench_function("parse_and_decode", |b| {
            b.iter(|| {
                for batch in read_all(&log) {
                    let view = frame_view(&batch);
                    black_box(table.build(&view, &decode::decode_all(&db, &view, None)));
                }
            })
        });
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
