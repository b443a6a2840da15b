//! What stages and the engine share, and nothing else: the drive a stage is working on, the
//! problems it reports (`Issue`, with a typed [`Reason`]), what a hook emits ([`Out`]), and the
//! traits a stage implements. No timely and no configuration parsing here: a stage is a plain
//! object that sees record batches, so it can be driven by the engine or, in tests, by
//! [`harness`].
//!
//! - A [`Source`] reads drives (`can_read`, `video_decode`): it is started on a drive and
//!   polled with a budget of batches until it says the drive is done.
//! - An [`Operator`] reads the outputs of other stages (`can_decode`, sinks): the engine calls
//!   its hooks for a drive's start, each batch on input `i`, each file fault, and the drive's
//!   end, once every input has ended the drive.
//! - A [`Stage`] is the validated configuration: its output ports with their schemas (computed
//!   from the input schemas when the pipeline is validated) and how to build one instance per
//!   worker.

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::domain::schema::TableKind;
/// The worker's context a stage instance is built with (defined with the run, re-exported for
/// the stages).
pub use crate::run::worker::{CoreBudget, StopFlag, WorkerCtx};
use arrow::datatypes::SchemaRef;
use arrow::record_batch::RecordBatch;
use serde::{Deserialize, Serialize};

/// Where a drive read from object storage was copied for its stages (`run::store`).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Origin {
    /// The spool folder that holds the drive's copies.
    pub spool: PathBuf,
    /// The drive's URL, which the spool folder stands for.
    pub url: String,
    /// Objects that could not be read: URL and why.
    pub failed: Vec<(String, String)>,
}

/// The drive a hook is called for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DriveCtx {
    /// The drive's position in the run's hand-out order (its dataflow timestamp).
    pub seq: u64,
    /// Drive id (folder name, file stem, or `id` from `drive.json`).
    pub id: Arc<str>,
    /// The drive folder (in the `files` layout: the drive's first file; see `files`).
    pub dir: PathBuf,
    /// In the `files` layout, the files with the drive's stem; empty for a drive folder.
    pub files: Vec<PathBuf>,
    /// For a drive in object storage, where its files were copied from.
    pub origin: Option<Arc<Origin>>,
}

impl DriveCtx {
    /// A drive folder.
    pub fn new(seq: u64, id: &str, dir: impl Into<PathBuf>) -> Self {
        Self { seq, id: id.into(), dir: dir.into(), files: Vec::new(), origin: None }
    }

    /// A file of the drive as messages name it: its URL for a drive in object storage (`file`
    /// under the spool folder), else the path itself.
    pub fn shown(&self, file: &str) -> String {
        match &self.origin {
            Some(o) => match Path::new(file).strip_prefix(&o.spool) {
                Ok(rest) if rest.as_os_str().is_empty() => o.url.clone(),
                Ok(rest) => format!("{}/{}", o.url.trim_end_matches('/'), rest.display()),
                Err(_) => file.to_string(),
            },
            None => file.to_string(),
        }
    }
}

macro_rules! reasons {
    ($($(#[doc = $doc:literal])* $variant:ident = $name:literal,)*) => {
        /// Why part of a drive was quarantined. The string name is what the quarantine table and
        /// the run summary store; it is stable across releases.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
        #[non_exhaustive]
        pub enum Reason {
            $($(#[doc = $doc])* #[serde(rename = $name)] $variant,)*
        }

        impl Reason {
            /// Every reason, in declaration order.
            pub const ALL: &'static [Reason] = &[$(Reason::$variant,)*];

            /// The stable name stored in the quarantine table.
            pub fn as_str(self) -> &'static str {
                match self {
                    $(Reason::$variant => $name,)*
                }
            }
        }
    };
}

reasons! {
    /// A file or folder could not be read.
    IoError = "io_error",
    /// A file matched the CAN globs but is no CAN log.
    NotACanLog = "not_a_can_log",
    /// Lines of a CAN log were skipped (counted in `bad_lines`).
    MalformedLines = "malformed_lines",
    /// Lines of a CAN log were repaired as the stage was told to (counted in `bad_lines`): their
    /// frames are kept.
    RepairedLines = "repaired_lines",
    /// A drive has no CAN log matching the stage's globs.
    NoCanLogFiles = "no_can_log_files",
    /// A drive has no video matching the stage's globs.
    NoVideoFiles = "no_video_files",
    /// A video file is empty.
    EmptyFile = "empty_file",
    /// A file matched the video globs but is no video.
    NotAVideo = "not_a_video",
    /// A video file was cut off (power loss, transfer): no index, or it ends early.
    Truncated = "truncated",
    /// A video file cut before its index, whose frames were salvaged from its data: they are
    /// kept, and flagged.
    TruncatedSalvaged = "truncated_salvaged",
    /// No GStreamer plugin for the file's container or codec.
    MissingPlugin = "missing_plugin",
    /// The decoder failed.
    DecodeError = "decode_error",
    /// A decoder produced nothing for `stall_timeout_s`.
    Stalled = "stalled",
    /// A file holds no video frames.
    NoVideo = "no_video",
    /// Frames of a video file were decoded after decoder errors (a damaged stream, concealed
    /// by the decoder), up to the next key frame: the rows are flagged in `frame_fault`.
    DecodeErrors = "decode_errors",
    /// Rows of a video file show a frame much older than their time (frames the decoder
    /// dropped, or a stream that stopped updating): flagged in `frame_fault`.
    Frozen = "frozen",
    /// A drive's video has a gap between files (a file missing or failed).
    VideoGap = "video_gap",
    /// GStreamer could not be initialised.
    GstreamerInit = "gstreamer_init",
    /// A GStreamer pipeline could not be built.
    Pipeline = "pipeline",
    /// A sink could not write a drive's rows.
    WriteFailed = "write_failed",
    /// A sink could not commit a drive's files.
    CommitFailed = "commit_failed",
    /// A stage failed on a drive for a reason of its own (the message says which).
    StageFailed = "stage_failed",
    /// A drive's video and CAN do not overlap: no frame could be labelled.
    NoOverlap = "no_overlap",
    /// Two video files of a drive cover the same time.
    VideoOverlap = "video_overlap",
    /// A drive's metadata file could not be used.
    BadMetadata = "bad_metadata",
    /// A drive's camera offset could not be estimated from its data with confidence.
    OffsetNotFound = "offset_not_found",
}

impl fmt::Display for Reason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl PartialEq<&str> for Reason {
    fn eq(&self, other: &&str) -> bool {
        self.as_str() == *other
    }
}

/// Something that went wrong with part of a drive; becomes a row of the quarantine table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Issue {
    /// The drive.
    pub drive: String,
    /// The file, if the problem is in one file.
    pub file: Option<String>,
    /// The stage id (filled in by the engine).
    pub stage: String,
    /// Why.
    pub reason: Reason,
    /// Human-readable message.
    pub message: String,
    /// Skipped lines, for `malformed_lines`.
    pub bad_lines: Option<u64>,
}

impl Reason {
    /// Whether the issue rejects a file or the drive whole (nothing of it was decoded), as
    /// opposed to damage within a file whose good part is kept.
    pub fn rejects(self) -> bool {
        matches!(
            self,
            Reason::IoError
                | Reason::NotACanLog
                | Reason::NoCanLogFiles
                | Reason::NoVideoFiles
                | Reason::EmptyFile
                | Reason::NotAVideo
                | Reason::Truncated
                | Reason::MissingPlugin
                | Reason::DecodeError
                | Reason::Stalled
                | Reason::NoVideo
                | Reason::GstreamerInit
                | Reason::Pipeline
        )
    }
}

impl Issue {
    /// An issue about `drive`.
    pub fn new(drive: &DriveCtx, reason: Reason, message: impl Into<String>) -> Self {
        Self {
            drive: drive.id.to_string(),
            file: None,
            stage: String::new(),
            reason,
            message: message.into(),
            bad_lines: None,
        }
    }

    /// The file it is about.
    pub fn file(mut self, path: &std::path::Path) -> Self {
        self.file = Some(path.display().to_string());
        self
    }

    /// Lines skipped.
    pub fn bad_lines(mut self, n: u64) -> Self {
        self.bad_lines = Some(n);
        self
    }
}

/// A counter of the run summary, declared by the stage kinds that count it
/// (`crate::stages::StageKind::counters`). Every stage of a pipeline keeps its own counts (the
/// key is the stage id, the counter and a part such as a drive or an event type), and a
/// counter's name means one thing across kinds: kinds that count the same thing share one
/// `static`, and the registry refuses two counters of one name
/// (`crate::stages::check_counters`).
#[derive(Debug)]
pub struct Counter {
    /// Its name (unique over the counters of every stage kind).
    pub name: &'static str,
    /// What it counts.
    pub about: &'static str,
}

impl Counter {
    /// Whether `self` and `other` are the one declaration.
    pub fn is(&self, other: &Counter) -> bool {
        std::ptr::eq(self, other)
    }
}

/// A stage's count: which stage, which counter, and which part of it (empty for the whole;
/// `[drive]`, `[event type]`, `[what, drive]`, as the counter's stage kind keeps it).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize)]
pub struct CountKey {
    /// The stage id.
    pub stage: String,
    /// The counter's name.
    pub counter: String,
    /// The part.
    pub part: Vec<String>,
}

impl CountKey {
    /// Whether this is a count of `counter`.
    pub fn is(&self, counter: &Counter) -> bool {
        self.counter == counter.name
    }
}

/// A statistic of the run summary. Tables and stage counters are kinds of their own, so a table
/// named like a counter (`videos`, `frames`) cannot add into it.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize)]
pub enum StatKey {
    /// Rows a table committed.
    Rows(String),
    /// Part files a table committed.
    Files(String),
    /// A stage's counter.
    Count(CountKey),
}

/// The run's counts, of every stage.
#[derive(Debug, Clone, Default)]
pub struct Counts(pub std::collections::BTreeMap<CountKey, i64>);

impl Counts {
    /// The counts of stage `stage`.
    pub fn of<'a>(&'a self, stage: &'a str) -> StageCounts<'a> {
        StageCounts { all: self, stage }
    }
}

/// One stage's counts, as [`Stage::report`] reads them.
#[derive(Debug, Clone, Copy)]
pub struct StageCounts<'a> {
    all: &'a Counts,
    stage: &'a str,
}

impl<'a> StageCounts<'a> {
    /// The stage's id.
    pub fn stage(&self) -> &'a str {
        self.stage
    }

    /// The stage's total of `counter` without a part (0 where nothing counted it).
    pub fn get(&self, counter: &Counter) -> i64 {
        self.parts(counter).filter(|(p, _)| p.is_empty()).map(|(_, n)| n).sum()
    }

    /// The stage's counts of `counter`, each with its part (the whole, with an empty part,
    /// included), in part order.
    pub fn parts(&self, counter: &'a Counter) -> impl Iterator<Item = (&'a [String], i64)> + 'a {
        let stage = self.stage;
        self.all.0.iter().filter(move |(k, _)| k.stage == stage && k.is(counter)).map(|(k, n)| (k.part.as_slice(), *n))
    }

    /// The stage's counts of `counter` with a part of one name (`[drive]`, `[event type]`).
    pub fn by(&self, counter: &'a Counter) -> impl Iterator<Item = (&'a str, i64)> + 'a {
        self.parts(counter).filter_map(|(p, n)| match p {
            [one] => Some((one.as_str(), n)),
            _ => None,
        })
    }
}

/// What `dashflow plan` knows of a drive before it runs, for [`Stage::forecast`].
#[derive(Debug, Clone, Copy)]
pub struct DriveOutline<'a> {
    /// Seconds of video.
    pub video_s: f64,
    /// Seconds of CAN.
    pub can_s: f64,
    /// The spans where both exist, on the CAN clock, ns.
    pub both: &'a [(i64, i64)],
}

/// What a stage will make of a drive, as [`Stage::forecast`] estimates it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Yield {
    /// Video frames out.
    Frames(u64),
    /// Clips, at most.
    Clips(u64),
}

/// A variant of a stage that a command asks for ([`Stage::variant`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Variant {
    /// `dashflow align`: the stage estimates each drive's camera offset and writes it, without
    /// labelling frames (`align`).
    EstimateOffsets,
}

/// What a stage says in the run summary ([`Stage::report`]).
#[derive(Debug, Clone, Default)]
pub struct Report {
    /// Lines of the text summary, each `label:  text`.
    pub lines: Vec<String>,
    /// Fields of the JSON summary. Where several stages give one field, numbers are added and
    /// objects merged ([`merge_json`]).
    pub json: serde_json::Map<String, serde_json::Value>,
}

impl Report {
    /// Adds a line of the text summary.
    pub fn line(&mut self, line: impl Into<String>) {
        self.lines.push(line.into());
    }

    /// Sets a field of the JSON summary.
    pub fn field(&mut self, name: &str, value: impl Into<serde_json::Value>) {
        self.json.insert(name.into(), value.into());
    }
}

/// Merges `from` into `into`: numbers are added, objects merged key by key, anything else
/// replaced.
pub fn merge_json(
    into: &mut serde_json::Map<String, serde_json::Value>,
    from: serde_json::Map<String, serde_json::Value>,
) {
    use serde_json::Value;
    for (k, v) in from {
        match (into.get_mut(&k), v) {
            (Some(Value::Object(a)), Value::Object(b)) => merge_json(a, b),
            (Some(Value::Number(a)), Value::Number(b)) => {
                let sum = match (a.as_i64(), b.as_i64()) {
                    (Some(x), Some(y)) => Value::from(x + y),
                    _ => Value::from(a.as_f64().unwrap_or(0.0) + b.as_f64().unwrap_or(0.0)),
                };
                into.insert(k, sum);
            }
            (_, v) => {
                into.insert(k, v);
            }
        }
    }
}

/// What a hook emits: batches on output ports, issues, file faults and statistics.
#[derive(Debug, Default)]
pub struct Out {
    stage: Arc<str>,
    /// Batches, each with its output port.
    pub batches: Vec<(usize, RecordBatch)>,
    /// Issues to quarantine.
    pub issues: Vec<Issue>,
    /// File faults to pass downstream (a file ended in a fault: rows already emitted from it
    /// are flagged by sinks).
    pub faults: Vec<Arc<Issue>>,
    /// Statistics for the run summary: (key, amount).
    pub stats: Vec<(StatKey, i64)>,
    /// The drive's part of the dataset statistics, of a table it committed.
    pub parts: Vec<(crate::domain::stats::Key, crate::domain::stats::Part)>,
}

impl Out {
    /// An empty output of stage `stage`.
    pub fn new(stage: &str) -> Self {
        Self { stage: stage.into(), ..Default::default() }
    }

    /// Emits a batch on output port `port`.
    pub fn batch(&mut self, port: usize, batch: RecordBatch) {
        self.batches.push((port, batch));
    }

    /// Reports an issue (a quarantine row).
    pub fn issue(&mut self, mut issue: Issue) {
        if issue.stage.is_empty() {
            issue.stage = self.stage.to_string();
        }
        self.issues.push(issue);
    }

    /// Reports a file that ended in a fault: a quarantine row, and a fault passed to every
    /// later stage, so the rows already emitted from the file can be flagged.
    pub fn fault(&mut self, mut issue: Issue) {
        if issue.stage.is_empty() {
            issue.stage = self.stage.to_string();
        }
        self.faults.push(Arc::new(issue.clone()));
        self.issues.push(issue);
    }

    /// Passes on a fault from an earlier stage.
    pub fn forward(&mut self, fault: &Arc<Issue>) {
        self.faults.push(fault.clone());
    }

    /// Adds `amount` to this stage's `counter` (its whole, without a part).
    pub fn count(&mut self, counter: &'static Counter, amount: i64) {
        self.count_in(counter, &[], amount);
    }

    /// Adds `amount` to one part of this stage's `counter` (a drive, an event type, ...).
    pub fn count_in(&mut self, counter: &'static Counter, part: &[&str], amount: i64) {
        let part = part.iter().map(|p| p.to_string()).collect();
        let key = CountKey { stage: self.stage.to_string(), counter: counter.name.into(), part };
        self.stats.push((StatKey::Count(key), amount));
    }

    /// The drive's part of the dataset statistics, of a table that committed it (gathered as
    /// its rows passed, for its manifest entry).
    pub fn drive_stats(
        &mut self,
        parts: impl IntoIterator<Item = (crate::domain::stats::Key, crate::domain::stats::Part)>,
    ) {
        self.parts.extend(parts);
    }

    /// Adds the rows and part files a table committed to the run summary.
    pub fn table_stat(&mut self, table: &str, rows: u64, files: usize) {
        self.stats.push((StatKey::Rows(table.into()), rows as i64));
        self.stats.push((StatKey::Files(table.into()), files as i64));
    }

    /// Whether nothing was emitted.
    pub fn is_empty(&self) -> bool {
        self.batches.is_empty()
            && self.issues.is_empty()
            && self.faults.is_empty()
            && self.stats.is_empty()
            && self.parts.is_empty()
    }
}

/// What a source says after a poll.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// The drive has more to read: poll again.
    More,
    /// The drive is done.
    Done,
}

/// A stage that reads drives. One drive at a time: `start_drive`, then `poll` until `Done`.
pub trait Source {
    /// Starts a drive (lists its files); may report issues.
    fn start_drive(&mut self, drive: &DriveCtx, out: &mut Out);
    /// Emits at most `budget` batches of the current drive.
    fn poll(&mut self, drive: &DriveCtx, budget: usize, out: &mut Out) -> Progress;
}

/// A stage that reads other stages' outputs. Drives may interleave (a buffered input can
/// receive the next drive while a streamed one finishes this one), so state is kept per drive.
pub trait Operator {
    /// The first input has started the drive.
    fn on_drive_start(&mut self, _drive: &DriveCtx, _out: &mut Out) {}
    /// A batch on input `input`. For a stage with buffered inputs, batches of its streamed
    /// inputs arrive only after every buffered input has ended the drive.
    fn on_batch(&mut self, drive: &DriveCtx, input: usize, batch: &RecordBatch, out: &mut Out);
    /// A file of the drive ended in a fault at an earlier stage. The default passes it on.
    fn on_file_fault(&mut self, _drive: &DriveCtx, _input: usize, fault: &Arc<Issue>, out: &mut Out) {
        out.forward(fault);
    }
    /// Every input has ended the drive: the last output of the drive.
    fn on_drive_end(&mut self, _drive: &DriveCtx, _out: &mut Out) {}
    /// After `on_drive_end`, more of the drive's last output, at most `budget` batches per
    /// call: for an operator that held a drive's rows until its end (`align` waiting for the
    /// drive's clock offset), so they go out a few at a time rather than all at once. The
    /// engine calls it until it says `Done`, then forwards the drive's end. Default: nothing.
    fn drain_drive(&mut self, _drive: &DriveCtx, _budget: usize, _out: &mut Out) -> Progress {
        Progress::Done
    }
}

/// One worker's instance of a stage.
pub enum Instance {
    /// Reads drives.
    Source(Box<dyn Source>),
    /// Reads other stages.
    Operator(Box<dyn Operator>),
}

/// How an input of a stage of several inputs is delivered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputMode {
    /// Batch by batch as it comes (the large side: frames).
    Streamed,
    /// Whole per drive, before any streamed input of that drive (the small side: kinematics).
    Buffered,
}

/// An input a stage kind takes.
#[derive(Debug, Clone, Copy)]
pub struct InputSlot {
    /// Name under `inputs:`.
    pub name: &'static str,
    /// Table kinds it reads, or `None` for any.
    pub tables: Option<&'static [TableKind]>,
    /// Streamed or buffered.
    pub mode: InputMode,
}

impl InputSlot {
    /// A streamed input of any table.
    pub const ANY: InputSlot = InputSlot { name: "input", tables: None, mode: InputMode::Streamed };
}

/// An output of a stage: its name (`stage.port` in `input:`), table kind and schema.
#[derive(Debug, Clone)]
pub struct Port {
    /// Port name.
    pub name: String,
    /// Table kind (its contract in `schemas/` where it has one).
    pub table: TableKind,
    /// The schema of its batches.
    pub schema: SchemaRef,
}

impl Port {
    /// A port.
    pub fn new(name: &str, table: TableKind, schema: SchemaRef) -> Self {
        Self { name: name.into(), table, schema }
    }
}

/// A validated stage: what it offers to later stages, and how to run it.
pub trait Stage: Send + Sync + fmt::Debug {
    /// Output ports; the first is the default for `input: stage`.
    fn outputs(&self) -> &[Port];
    /// The table it writes, for a sink.
    fn writes(&self) -> Option<&str> {
        None
    }
    /// One instance for one worker.
    fn instantiate(&self, worker: &WorkerCtx) -> Instance;
    /// Called once, on process 0, after every drive of the run is committed: for what is
    /// computed over the whole output (a dataset's description). Returns a line for the run
    /// summary; an error becomes a warning of the run.
    fn finish_run(&self) -> Result<Option<String>, String> {
        Ok(None)
    }
    /// What this stage decided about `drive` from more than the drive and the configuration
    /// (a split balanced over the hours of the fleet found at validation): part of the drive's
    /// fingerprint, so that a drive whose assignment moved is redone by an incremental run.
    /// `None` (the default) for a stage that decides nothing so.
    fn drive_state(&self, _drive: &str) -> Option<String> {
        None
    }

    /// Whether [`Stage::drive_state`] depends on the drives found at validation: a long-lived
    /// run (`watch`) then validates the pipeline again before each round.
    fn depends_on_fleet(&self) -> bool {
        false
    }

    /// What the stage says in the run summary, from its counts: the text lines and JSON fields
    /// of what it counted (the engine adds the rows of the tables). Default: nothing.
    fn report(&self, _counts: &StageCounts<'_>) -> Report {
        Report::default()
    }

    /// What the stage will make of a drive, for `dashflow plan`. Default: nothing it forecasts.
    fn forecast(&self, _drive: &DriveOutline<'_>) -> Vec<Yield> {
        Vec::new()
    }

    /// The CAN database the stage decodes with, for the commands that decode CAN as a
    /// pipeline does (`dashflow inspect --pipeline`). Default: none.
    fn can_database(&self) -> Option<&Arc<crate::can::dbc::Database>> {
        None
    }

    /// A variant of the stage for a command; `None` when it has none.
    fn variant(&self, _variant: Variant) -> Option<Arc<dyn Stage>> {
        None
    }
}

/// Runs stages on batches without timely: calls the hooks in the order the engine does and
/// collects what they emit. For the unit tests of every stage.
pub mod harness {
    use super::*;

    /// An operator instance under test.
    pub struct Harness {
        op: Box<dyn Operator>,
        stage: String,
    }

    impl Harness {
        /// Instantiates `stage` (which must be an operator) as worker 0 of 1.
        pub fn new(stage: &dyn Stage) -> Self {
            match stage.instantiate(&WorkerCtx::default()) {
                Instance::Operator(op) => Self { op, stage: "test".into() },
                Instance::Source(_) => panic!("{stage:?} is a source: use `run_source`"),
            }
        }

        /// The drive starts.
        pub fn start(&mut self, drive: &DriveCtx) -> Out {
            let mut out = Out::new(&self.stage);
            self.op.on_drive_start(drive, &mut out);
            out
        }

        /// A batch on input `input`.
        pub fn batch(&mut self, drive: &DriveCtx, input: usize, batch: &RecordBatch) -> Out {
            let mut out = Out::new(&self.stage);
            self.op.on_batch(drive, input, batch, &mut out);
            out
        }

        /// A file fault from an earlier stage.
        pub fn fault(&mut self, drive: &DriveCtx, input: usize, fault: Issue) -> Out {
            let mut out = Out::new(&self.stage);
            self.op.on_file_fault(drive, input, &Arc::new(fault), &mut out);
            out
        }

        /// The drive ends (with everything `drain_drive` emits, one batch at a time).
        pub fn end(&mut self, drive: &DriveCtx) -> Out {
            let mut out = Out::new(&self.stage);
            self.op.on_drive_end(drive, &mut out);
            let mut calls = 0;
            while self.op.drain_drive(drive, 1, &mut out) == Progress::More {
                calls += 1;
                assert!(calls < 10_000_000, "the operator never finished draining the drive");
            }
            out
        }

        /// A whole drive: start, the batches in order, end; everything emitted, in order.
        pub fn drive(&mut self, drive: &DriveCtx, batches: &[(usize, RecordBatch)]) -> Out {
            let mut all = self.start(drive);
            for (i, b) in batches {
                let o = self.batch(drive, *i, b);
                merge(&mut all, o);
            }
            let o = self.end(drive);
            merge(&mut all, o);
            all
        }
    }

    /// Runs a source over one drive to its end, polling with `budget`.
    pub fn run_source(stage: &dyn Stage, drive: &DriveCtx, budget: usize) -> Out {
        let Instance::Source(mut src) = stage.instantiate(&WorkerCtx::default()) else {
            panic!("{stage:?} is not a source")
        };
        let mut out = Out::new("test");
        src.start_drive(drive, &mut out);
        let mut polls = 0;
        while src.poll(drive, budget, &mut out) == Progress::More {
            polls += 1;
            assert!(polls < 10_000_000, "the source never finished the drive");
        }
        out
    }

    /// Appends `b` to `a`.
    pub fn merge(a: &mut Out, b: Out) {
        a.batches.extend(b.batches);
        a.issues.extend(b.issues);
        a.faults.extend(b.faults);
        a.stats.extend(b.stats);
    }

    /// The sum of a counter over its parts.
    pub fn stat(out: &Out, counter: &Counter) -> i64 {
        out.stats.iter().filter(|(k, _)| matches!(k, StatKey::Count(c) if c.is(counter))).map(|(_, v)| v).sum()
    }

    /// The sum of one part of a counter.
    pub fn stat_in(out: &Out, counter: &Counter, part: &[&str]) -> i64 {
        let is = |c: &CountKey| c.is(counter) && c.part.iter().map(String::as_str).eq(part.iter().copied());
        out.stats.iter().filter(|(k, _)| matches!(k, StatKey::Count(c) if is(c))).map(|(_, v)| v).sum()
    }

    /// The rows and part files a table committed, as its statistics say.
    pub fn table_stat(out: &Out, table: &str) -> (i64, i64) {
        let sum = |want: &dyn Fn(&StatKey) -> bool| out.stats.iter().filter(|(k, _)| want(k)).map(|(_, v)| v).sum();
        (sum(&|k| matches!(k, StatKey::Rows(t) if t == table)), sum(&|k| matches!(k, StatKey::Files(t) if t == table)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reason_names_are_their_serde_names() {
        for r in Reason::ALL {
            assert_eq!(serde_json::to_value(r).unwrap(), serde_json::Value::String(r.as_str().into()));
        }
        assert_eq!(Reason::Truncated, "truncated");
    }

    #[test]
    fn core_budget_divides_among_busy_workers() {
        let b = CoreBudget::new(4);
        assert_eq!(b.share(), 4);
        b.set_busy(true);
        b.set_busy(true);
        assert_eq!(b.share(), 2);
        for _ in 0..3 {
            b.set_busy(true);
        }
        assert_eq!(b.share(), 1);
    }

    #[test]
    fn core_budget_counts_the_idle_workers_that_drives_left_will_keep_busy() {
        let b = CoreBudget::for_workers(4, 2);
        b.set_busy(true);
        assert_eq!(b.share(), 4, "one drive in all: every core for it");
        b.set_left(5);
        assert_eq!(b.share(), 2, "the other worker gets one of the five next");
        b.set_busy(true);
        assert_eq!(b.share(), 2, "no more workers than there are");
        b.set_busy(false);
        b.set_left(0);
        assert_eq!(b.share(), 4, "the queue is dry: the last drive gets the idle worker's cores");
    }
}
