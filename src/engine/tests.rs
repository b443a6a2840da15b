//! The engine with small test stages: lifecycle order, the gate of a stage with a buffered and
//! a streamed input, end-of-drive output, hand-out to free workers, and identical files for 1
//! and 2 workers.

use crate::domain::schema::TableKind;
use std::path::Path;
use std::sync::{Arc, Mutex};

use arrow::array::{ArrayRef, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use arrow::record_batch::RecordBatch;

use super::{RunOptions, run};
use crate::config::{DriveLayout, DrivesSpec};
use crate::plan::{InputRef, Pipeline, StageDecl};
use crate::stage::{
    Counter, DriveCtx, InputMode, Instance, Operator, Out, Port, Progress, Report, Source, Stage, StageCounts,
    WorkerCtx,
};
use crate::stages::StageKind;
use crate::stages::parquet_sink::{ParquetSink, SinkSpec};

type Log = Arc<Mutex<Vec<String>>>;

fn schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("drive", DataType::Utf8, false),
        Field::new("side", DataType::Utf8, false),
        Field::new("n", DataType::UInt64, false),
    ]))
}

fn batch(drive: &str, side: &str, n: u64) -> RecordBatch {
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec![drive])),
        Arc::new(StringArray::from(vec![side])),
        Arc::new(UInt64Array::from(vec![n])),
    ];
    RecordBatch::try_new(schema(), cols).unwrap()
}

/// Batches a test source emitted.
static EMITTED: Counter = Counter { name: "emitted", about: "batches a test source emitted" };
/// A counter no kind declares.
static UNDECLARED: Counter = Counter { name: "undeclared", about: "a counter no kind declares" };
/// The kind of every test stage.
static TEST_KIND: StageKind = StageKind {
    name: "test",
    inputs: &[],
    parse: |_, _, _| None,
    keys: crate::stages::keys_of::<()>,
    counters: &[&EMITTED],
};

/// Emits `batches` one-row batches per drive, one per poll, logging and counting each.
#[derive(Debug)]
struct TestSource {
    side: &'static str,
    batches: u64,
    log: Log,
    ports: [Port; 1],
    /// Time each batch takes.
    pace: std::time::Duration,
    /// Counts [`UNDECLARED`] once per drive.
    undeclared: bool,
}

impl TestSource {
    fn new(side: &'static str, batches: u64, log: &Log) -> Self {
        let pace = std::time::Duration::ZERO;
        let ports = [Port::new("out", TableKind::Selected, schema())];
        Self { side, batches, log: log.clone(), ports, pace, undeclared: false }
    }
}

struct SourceRun {
    undeclared: bool,
    pace: std::time::Duration,
    side: &'static str,
    batches: u64,
    next: u64,
    worker: usize,
    log: Log,
}

impl Stage for TestSource {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }
    fn instantiate(&self, w: &WorkerCtx) -> Instance {
        let (side, batches, log, undeclared) = (self.side, self.batches, self.log.clone(), self.undeclared);
        Instance::Source(Box::new(SourceRun {
            undeclared,
            pace: self.pace,
            side,
            batches,
            next: 0,
            worker: w.index,
            log,
        }))
    }
    fn report(&self, c: &StageCounts<'_>) -> Report {
        let mut r = Report::default();
        r.line(format!("emitted:     {}: {}", c.stage(), c.get(&EMITTED)));
        r.field("emitted", c.get(&EMITTED));
        r
    }
}

impl Source for SourceRun {
    fn start_drive(&mut self, drive: &DriveCtx, out: &mut Out) {
        if self.undeclared {
            out.count(&UNDECLARED, 1);
        }
        self.next = 0;
        self.log.lock().unwrap().push(format!("{} start {} w{}", self.side, drive.id, self.worker));
    }
    fn poll(&mut self, drive: &DriveCtx, _budget: usize, out: &mut Out) -> Progress {
        if self.next == self.batches {
            return Progress::Done;
        }
        std::thread::sleep(self.pace);
        self.log.lock().unwrap().push(format!("{} emit {} {}", self.side, drive.id, self.next));
        out.batch(0, batch(&drive.id, self.side, self.next));
        out.count(&EMITTED, 1);
        self.next += 1;
        Progress::More
    }
}

/// Two inputs, `small` buffered and `large` streamed; logs every hook and emits one row per
/// drive at its end with the number of rows seen on each input.
#[derive(Debug)]
struct Join {
    log: Log,
    ports: [Port; 1],
}

struct JoinRun {
    log: Log,
    seen: std::collections::HashMap<u64, [u64; 2]>,
}

impl Stage for Join {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }
    fn instantiate(&self, _w: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(JoinRun { log: self.log.clone(), seen: Default::default() }))
    }
}

impl Operator for JoinRun {
    fn on_drive_start(&mut self, drive: &DriveCtx, _out: &mut Out) {
        self.log.lock().unwrap().push(format!("join start {}", drive.id));
    }
    fn on_batch(&mut self, drive: &DriveCtx, input: usize, batch: &RecordBatch, out: &mut Out) {
        let side = ["small", "large"][input];
        self.log.lock().unwrap().push(format!("join {side} {}", drive.id));
        self.seen.entry(drive.seq).or_default()[input] += batch.num_rows() as u64;
        out.batch(0, batch.clone());
    }
    fn on_drive_end(&mut self, drive: &DriveCtx, out: &mut Out) {
        self.log.lock().unwrap().push(format!("join end {}", drive.id));
        let [s, l] = self.seen.remove(&drive.seq).unwrap_or_default();
        out.batch(0, batch(&drive.id, "total", s * 100 + l));
    }
}

/// Logs what reaches it.
#[derive(Debug)]
struct Recorder {
    log: Log,
}

struct RecorderRun {
    log: Log,
}

impl Stage for Recorder {
    fn outputs(&self) -> &[Port] {
        &[]
    }
    fn writes(&self) -> Option<&str> {
        Some("recorded")
    }
    fn instantiate(&self, _w: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(RecorderRun { log: self.log.clone() }))
    }
}

impl Operator for RecorderRun {
    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, _out: &mut Out) {
        use arrow::array::AsArray;
        let side = batch.column(1).as_string::<i32>().value(0).to_string();
        let n = batch.column(2).as_primitive::<arrow::datatypes::UInt64Type>().value(0);
        self.log.lock().unwrap().push(format!("sink {side} {} {n}", drive.id));
    }
    fn on_drive_end(&mut self, drive: &DriveCtx, _out: &mut Out) {
        self.log.lock().unwrap().push(format!("sink end {}", drive.id));
    }
}

fn decl(id: &str, inputs: Vec<InputRef>, stage: Arc<dyn Stage>) -> StageDecl {
    StageDecl { id: id.into(), kind: &TEST_KIND, pos: Default::default(), inputs, stage }
}

fn input(stage: usize, mode: InputMode) -> InputRef {
    InputRef { stage, port: 0, mode }
}

/// Drive folders `d0..`, with `sizes[i]` bytes each (drives are handed out largest first).
fn drives(root: &Path, sizes: &[usize]) -> DrivesSpec {
    for (i, n) in sizes.iter().enumerate() {
        let d = root.join(format!("d{i}"));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("data"), vec![0u8; *n]).unwrap();
    }
    DrivesSpec {
        path: root.into(),
        can: Vec::new(),
        video: Vec::new(),
        metadata: "drive.json".into(),
        include: Vec::new(),
        layout: DriveLayout::Folders,
    }
}

/// small source -> join.small (buffered); large source -> join.large (streamed); join -> sink.
fn join_pipeline(root: &Path, sizes: &[usize], log: &Log, sink: Arc<dyn Stage>) -> Pipeline {
    paced_join_pipeline(root, sizes, log, sink, std::time::Duration::ZERO)
}

/// The join pipeline with each large batch taking `pace`.
fn paced_join_pipeline(
    root: &Path,
    sizes: &[usize],
    log: &Log,
    sink: Arc<dyn Stage>,
    pace: std::time::Duration,
) -> Pipeline {
    let stages = vec![
        decl("small", Vec::new(), Arc::new(TestSource::new("small", 3, log))),
        decl("large", Vec::new(), Arc::new(TestSource { pace, ..TestSource::new("large", 5, log) })),
        decl(
            "join",
            vec![input(0, InputMode::Buffered), input(1, InputMode::Streamed)],
            Arc::new(Join { log: log.clone(), ports: [Port::new("out", TableKind::Selected, schema())] }),
        ),
        decl("sink", vec![input(2, InputMode::Streamed)], sink),
    ];
    Pipeline {
        file: root.join("test.yaml"),
        name: "test".into(),
        drives: drives(&root.join("drives"), sizes),
        output: root.join("out"),
        tables: Default::default(),
        stages,
        warnings: Vec::new(),
        fingerprint: String::new(),
    }
}

fn position(log: &[String], entry: &str) -> usize {
    log.iter().position(|l| l == entry).unwrap_or_else(|| panic!("no `{entry}` in {log:#?}"))
}

#[test]
fn lifecycle_gate_and_end_of_drive_output() {
    let tmp = tempfile::tempdir().unwrap();
    let log: Log = Arc::default();
    let p = join_pipeline(tmp.path(), &[300, 200, 100], &log, Arc::new(Recorder { log: log.clone() }));
    // Two drives in flight: the small side of the next drive is read while the large side of
    // the first streams, and the gate still holds each drive's large side back.
    let summary = run(Arc::new(p), &RunOptions { drives_in_flight: 2, ..Default::default() }).unwrap();
    assert_eq!(summary.drives, 3);
    let log = log.lock().unwrap().clone();
    for d in ["d0", "d1", "d2"] {
        let start = position(&log, &format!("join start {d}"));
        let small = format!("join small {d}");
        assert_eq!(log.iter().filter(|l| **l == small).count(), 3, "{log:#?}");
        let last_small = log.iter().rposition(|l| *l == small).unwrap();
        // The gate: the large side's source does not read a drive before the join has all of
        // its small side.
        let first_large = position(&log, &format!("large emit {d} 0"));
        assert!(start < last_small && last_small < first_large, "{d}: {log:#?}");
        // End-of-drive output reaches the sink before the sink's end of the drive.
        let total = position(&log, &format!("sink total {d} 305"));
        let join_end = position(&log, &format!("join end {d}"));
        let sink_end = position(&log, &format!("sink end {d}"));
        assert!(join_end < total && total < sink_end, "{d}: {log:#?}");
        let rows = log.iter().filter(|l| l.starts_with("sink ") && l.contains(&format!(" {d} "))).count();
        assert_eq!(rows, 3 + 5 + 1, "{d}: {log:#?}");
        assert_eq!(log.iter().filter(|l| **l == format!("sink end {d}")).count(), 1);
    }
    // Largest first.
    let starts: Vec<&String> = log.iter().filter(|l| l.starts_with("small start")).collect();
    assert_eq!(starts, ["small start d0 w0", "small start d1 w0", "small start d2 w0"]);
}

#[test]
fn drives_go_to_free_workers() {
    let tmp = tempfile::tempdir().unwrap();
    let log: Log = Arc::default();
    // Two drives whose ids hashed to the same worker under the old routing; each long enough
    // (0.25 s) that the second worker asks for one before the first is done.
    let recorder = Arc::new(Recorder { log: log.clone() });
    let p = paced_join_pipeline(tmp.path(), &[100, 100], &log, recorder, std::time::Duration::from_millis(50));
    run(Arc::new(p), &RunOptions { workers: 2, ..Default::default() }).unwrap();
    let log = log.lock().unwrap().clone();
    let mut workers: Vec<&str> =
        log.iter().filter(|l| l.starts_with("large start")).map(|l| l.rsplit(' ').next().unwrap()).collect();
    workers.sort();
    assert_eq!(workers, ["w0", "w1"], "{log:#?}");
}

#[test]
fn identical_files_for_one_and_two_workers() {
    let tmp = tempfile::tempdir().unwrap();
    let mut trees = Vec::new();
    for workers in [1, 2] {
        let root = tmp.path().join(format!("w{workers}"));
        let log: Log = Arc::default();
        let spec = SinkSpec {
            table: "joined".into(),
            max_rows_per_file: 4,
            row_group_rows: 2,
            row_group_bytes: 1 << 20,
            zstd_level: 3,
            partition_by: None,
            describe: false,
        };
        let sink = Arc::new(ParquetSink::new(spec, &root.join("out"), TableKind::Selected, None));
        let p = join_pipeline(&root, &[500, 400, 300, 200, 100], &log, sink);
        let s = run(Arc::new(p), &RunOptions { workers, ..Default::default() }).unwrap();
        assert_eq!(s.tables["joined"].0, 5 * 9, "{s}");
        trees.push(files(&root.join("out")));
    }
    assert!(trees[0].len() > 10);
    assert!(trees[0] == trees[1], "1 vs 2 workers differ");
}

/// Every file under `dir` but the run summary: (relative path, bytes).
fn files(dir: &Path) -> Vec<(std::path::PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                // The manifest's entries name the drive folders and the time they were written.
                if p.file_name().unwrap() != "_manifest" {
                    stack.push(p);
                }
            } else if p.file_name().unwrap() != "_dashflow_summary.json" {
                out.push((p.strip_prefix(dir).unwrap().to_path_buf(), std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

/// Holds every batch of a drive and gives them back at its end, one per `drain_drive` call.
#[derive(Debug)]
struct Holder {
    log: Log,
    ports: [Port; 1],
}

struct HolderRun {
    log: Log,
    held: std::collections::HashMap<u64, std::collections::VecDeque<RecordBatch>>,
}

impl Stage for Holder {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }
    fn instantiate(&self, _w: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(HolderRun { log: self.log.clone(), held: Default::default() }))
    }
}

impl Operator for HolderRun {
    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, _out: &mut Out) {
        self.held.entry(drive.seq).or_default().push_back(batch.clone());
    }
    fn drain_drive(&mut self, drive: &DriveCtx, budget: usize, out: &mut Out) -> Progress {
        assert!(budget >= 1);
        let q = self.held.entry(drive.seq).or_default();
        if let Some(b) = q.pop_front() {
            self.log.lock().unwrap().push(format!("drain {} {}", drive.id, q.len()));
            out.batch(0, b);
        }
        if q.is_empty() {
            self.held.remove(&drive.seq);
            Progress::Done
        } else {
            Progress::More
        }
    }
}

// An operator that held a drive's rows (align waiting for its clock offset) gives them back at
// the drive's end a few at a time: each reaches the sink before the drive's end, and the sink
// sees the first ones before the last are drained (they never all sit in one activation).
#[test]
fn held_rows_are_drained_a_few_at_a_time_before_the_drive_ends() {
    let tmp = tempfile::tempdir().unwrap();
    let log: Log = Arc::default();
    let stages = vec![
        decl("large", Vec::new(), Arc::new(TestSource::new("large", 9, &log))),
        decl(
            "hold",
            vec![input(0, InputMode::Streamed)],
            Arc::new(Holder { log: log.clone(), ports: [Port::new("out", TableKind::Selected, schema())] }),
        ),
        decl("sink", vec![input(1, InputMode::Streamed)], Arc::new(Recorder { log: log.clone() })),
    ];
    let p = Pipeline {
        file: tmp.path().join("test.yaml"),
        name: "test".into(),
        drives: drives(&tmp.path().join("drives"), &[200, 100]),
        output: tmp.path().join("out"),
        tables: Default::default(),
        stages,
        warnings: Vec::new(),
        fingerprint: String::new(),
    };
    run(Arc::new(p), &RunOptions { workers: 1, ..Default::default() }).unwrap();
    let log = log.lock().unwrap().clone();
    for d in ["d0", "d1"] {
        let sunk: Vec<usize> = (0..9).map(|n| position(&log, &format!("sink large {d} {n}"))).collect();
        assert!(sunk.windows(2).all(|w| w[0] < w[1]), "{d}: out of order: {log:#?}");
        let end = position(&log, &format!("sink end {d}"));
        assert!(sunk.iter().all(|&i| i < end), "{d}: {log:#?}");
        assert!(sunk[0] < position(&log, &format!("drain {d} 0")), "{d}: drained all at once: {log:#?}");
    }
}

#[test]
fn each_stage_keeps_and_reports_its_own_counts() {
    let tmp = tempfile::tempdir().unwrap();
    let log: Log = Arc::default();
    let mut p = join_pipeline(tmp.path(), &[300, 200, 100], &log, Arc::new(Recorder { log: log.clone() }));
    // Two stages of one kind count one counter: each keeps its own.
    let summary = run(Arc::new(p.clone()), &RunOptions { workers: 2, ..Default::default() }).unwrap();
    assert_eq!(summary.counts.of("small").get(&EMITTED), 3 * 3);
    assert_eq!(summary.counts.of("large").get(&EMITTED), 3 * 5);
    let text = summary.to_string();
    assert!(text.contains("emitted:     small: 9\nemitted:     large: 15\n"), "in pipeline order: {text}");
    assert_eq!(summary.to_json()["emitted"], 9 + 15, "a field several stages give adds up");
    assert!(summary.warnings.is_empty(), "{:?}", summary.warnings);
    // A counter the stage's kind does not declare is a warning of the run, not lost.
    p.stages[0].stage = Arc::new(TestSource { undeclared: true, ..TestSource::new("small", 3, &log) });
    let opts = RunOptions { manifest: None, ..Default::default() };
    let summary = run(Arc::new(p), &opts).unwrap();
    assert_eq!(summary.warnings, ["stage `small` counted `undeclared`, which its kind does not declare"]);
}
