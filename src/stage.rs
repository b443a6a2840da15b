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
use std::path::PathBuf;
use std::sync::Arc;

use crate::domain::schema::TableKind;
/// The worker's context a stage instance is built with (defined with the run, re-exported for
/// the stages).
pub use crate::run::worker::{CoreBudget, StopFlag, WorkerCtx};
use arrow::datatypes::SchemaRef;
use arrow::record_batch::RecordBatch;
use serde::{Deserialize, Serialize};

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
}

impl DriveCtx {
    /// A drive folder.
    pub fn new(seq: u64, id: &str, dir: impl Into<PathBuf>) -> Self {
        Self { seq, id: id.into(), dir: dir.into(), files: Vec::new() }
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

/// A statistic of the run summary. Tables and stage counters are kinds of their own, so a table
/// named like a counter (`videos`, `frames`) cannot add into it.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize)]
pub enum StatKey {
    /// Rows a table committed.
    Rows(String),
    /// Part files a table committed.
    Files(String),
    /// A stage's counter (`frames`, `video_files`, `coverage_ms/both/<drive>`, ...).
    Count(String),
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

    /// Adds to a counter of the run summary.
    pub fn stat(&mut self, key: impl Into<String>, amount: i64) {
        self.stats.push((StatKey::Count(key.into()), amount));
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

    /// A variant of the stage for a command (`dashflow align` asks `align` for
    /// `estimate_offsets`); `None` when it has none.
    fn variant(&self, _name: &str) -> Option<Arc<dyn Stage>> {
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

    /// The sum of a statistic.
    pub fn stat(out: &Out, key: &str) -> i64 {
        out.stats.iter().filter(|(k, _)| matches!(k, StatKey::Count(c) if c == key)).map(|(_, v)| v).sum()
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
