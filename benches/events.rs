//! The `events` stage with the default rule set (`pipelines/events.yaml`) over the kinematics
//! of a generated 10-hour fleet of uneven drives (30 to 90 minutes, CAN at the RAV4's message
//! rates, every kind of event), and over the real RAV4 log's kinematics where ../shared/data
//! exists. The CAN logs are read and decoded once, outside the measurement; what is measured
//! is the stage alone: buffering a drive's rows, the 10 Hz grid, the derived signals and the
//! rules. Prints the CPU seconds per hour of drive once before criterion's runs.
#![allow(missing_docs)] // criterion_group! generates undocumented items

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::time::Instant;

use arrow::record_batch::RecordBatch;
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use dashflow::stage::DriveCtx;
use dashflow::stage::harness::{Harness, run_source};

const MINUTES: [f64; 10] = [30.0, 45.0, 60.0, 75.0, 90.0, 30.0, 45.0, 60.0, 75.0, 90.0];

/// The pipeline's read, decode and events stages, for drives under `drives` decoded by `dbc`.
fn stages(drives: &Path, dbc: &Path, layout: &str) -> dashflow::plan::Pipeline {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let text = format!(
        "name: bench_events\ndrives:\n  path: {d}\n  layout: {layout}\n  can: [\"can.csv\", \"can.log\", \"*.csv\"]\noutput:\n  path: {d}/out\nstages:\n  - id: read\n    type: can_read\n  - id: decode\n    type: can_decode\n    dbc: {dbc}\n    kinematics:\n      buses: [0]\n      speed_kmh: {{ message: SPEED, signal: SPEED }}\n      yaw_rate_dps: {{ message: KINEMATICS, signal: YAW_RATE }}\n      lead_distance_m: {{ message: DSU_CRUISE, signal: LEAD_DISTANCE }}\n      lead_rel_speed_kmh: {{ message: DSU_CRUISE, signal: REL_SPEED, unit: m/s }}\n      lead_present: {{ message: DSU_CRUISE, signal: LEAD_DISTANCE, no_lead_at_least: 252 }}\n  - id: events\n    type: events\n    input: decode.kinematics\n    rules_from: {rules}\n  - id: sink\n    type: parquet_sink\n    input: events\n    table: events\n",
        d = drives.display(),
        dbc = dbc.display(),
        rules = root.join("pipelines/events.yaml").display(),
    );
    dashflow::plan::load_str(&text, &drives.join("bench.yaml"), &|_| None).expect("pipeline")
}

/// Each drive's kinematics batches (read and decoded once).
fn kinematics(p: &dashflow::plan::Pipeline, drives: &[DriveCtx]) -> Vec<Vec<RecordBatch>> {
    drives
        .iter()
        .map(|d| {
            let frames = run_source(p.stages[0].stage.as_ref(), d, 1_000_000);
            let mut decode = Harness::new(p.stages[1].stage.as_ref());
            let out = decode.drive(d, &frames.batches.iter().map(|(_, b)| (0, b.clone())).collect::<Vec<_>>());
            // Port 1 of can_decode is the kinematics table.
            out.batches.into_iter().filter(|(port, _)| *port == 1).map(|(_, b)| b).collect()
        })
        .collect()
}

/// This process's user + system CPU time, s (from /proc: clock ticks of 10 ms).
fn cpu_s() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let fields: Vec<&str> = stat.rsplit(')').next().unwrap_or("").split_whitespace().collect();
    let tick = |i: usize| fields.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}

fn run_events(p: &dashflow::plan::Pipeline, drives: &[DriveCtx], kin: &[Vec<RecordBatch>]) -> usize {
    let mut events = Harness::new(p.stages[2].stage.as_ref());
    let mut found = 0;
    for (d, batches) in drives.iter().zip(kin) {
        let out = events.drive(d, &batches.iter().map(|b| (0, b.clone())).collect::<Vec<_>>());
        found += out.batches.iter().filter(|(port, _)| *port == 0).map(|(_, b)| b.num_rows()).sum::<usize>();
    }
    found
}

fn group(c: &mut Criterion, name: &str, p: &dashflow::plan::Pipeline, drives: &[DriveCtx], hours: f64) {
    let kin = kinematics(p, drives);
    let rows: usize = kin.iter().flatten().map(|b| b.num_rows()).sum();
    let (t0, c0) = (Instant::now(), cpu_s());
    let found = run_events(p, drives, &kin);
    let (wall, cpu) = (t0.elapsed().as_secs_f64(), cpu_s() - c0);
    println!(
        "events/{name}: {hours:.2} h of drive, {rows} kinematics rows, {found} events: {cpu:.3} s CPU ({wall:.3} s wall), {:.3} s CPU per hour of drive",
        cpu / hours
    );
    let mut g = c.benchmark_group(format!("events/{name}"));
    g.sample_size(10);
    g.throughput(Throughput::Elements(rows as u64));
    g.bench_function("rules_over_kinematics", |b| b.iter(|| black_box(run_events(p, drives, &kin))));
    g.finish();
}

fn bench(c: &mut Criterion) {
    let tmp = tempfile::tempdir().unwrap();
    let mut drives = Vec::new();
    for (i, minutes) in MINUTES.iter().enumerate() {
        let dir = tmp.path().join(format!("part{i}"));
        let cfg = dashflow::synth::SynthConfig {
            drives: 1,
            minutes: *minutes,
            seed: 100 + i as u64,
            video: None,
            ..Default::default()
        };
        dashflow::synth::generate(&dir, &cfg).unwrap();
        drives.push(DriveCtx::new(i as u64, &format!("drive_{i}"), dir.join("drive_000")));
    }
    let dbc = tmp.path().join("part0/dashflow_synth.dbc");
    let p = stages(tmp.path(), &dbc, "folders");
    group(c, "fleet_10h", &p, &drives, MINUTES.iter().sum::<f64>() / 60.0);
    let shared = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    if shared.is_dir() {
        let p = stages(&shared.join("can"), &shared.join("dbc/strym_toyota_rav4_2019.dbc"), "files");
        let log = shared.join("can/rav4_2020-02-03_following.csv");
        let mut d = DriveCtx::new(0, "rav4", &log);
        d.files = vec![log.clone()];
        group(c, "rav4_following", &p, &[d], 115.26 / 3600.0);
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
