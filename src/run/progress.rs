//! A run's progress while it goes: counters the engine updates as drives are taken, read and
//! committed (atomics and one small map, touched once per batch a source emits), and the two
//! ways `dashflow run` shows them: live bars on a terminal (`indicatif`), or a structured
//! `tracing` line every few seconds when the output is a file or a pipe. A leaf module: no
//! timely, no configuration.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::domain::schema::TableKind;
use arrow::array::{Array, AsArray};
use arrow::datatypes::TimestampNanosecondType;
use arrow::record_batch::RecordBatch;

/// The `tracing` target of the progress lines.
pub const TARGET: &str = "dashflow::run::progress";

/// What the rows of a source's output are, for the counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rows {
    /// Decoded video frames.
    VideoFrames,
    /// CAN frames read from logs.
    CanFrames,
    /// Anything else (counted in neither).
    Other,
}

impl Rows {
    /// The kind of a port's table.
    pub fn of_table(table: TableKind) -> Self {
        if table.is_video_frames() {
            Self::VideoFrames
        } else if table == TableKind::CanFrames {
            Self::CanFrames
        } else {
            Self::Other
        }
    }
}

/// The live counters of one process's run.
#[derive(Debug, Default)]
pub struct RunProgress {
    drives_total: AtomicU64,
    bytes_total: AtomicU64,
    drives_done: AtomicU64,
    bytes_done: AtomicU64,
    video_frames: AtomicU64,
    can_frames: AtomicU64,
    issues: AtomicU64,
    /// Nanoseconds of drive time of the committed drives (the span their rows' `time` covers).
    drive_ns_done: AtomicI64,
    /// Per drive in flight: its input bytes and the span of `time` seen so far.
    open: Mutex<HashMap<u64, OpenDrive>>,
    finished: AtomicBool,
}

#[derive(Debug, Default, Clone, Copy)]
struct OpenDrive {
    bytes: u64,
    span: Option<(i64, i64)>,
}

/// The counters at one instant.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Snapshot {
    /// Drives of the run (known on the process that lists them).
    pub drives_total: u64,
    /// Drives committed.
    pub drives_done: u64,
    /// Input bytes of all drives, and of those committed.
    pub bytes_total: u64,
    /// Input bytes of the committed drives.
    pub bytes_done: u64,
    /// Video frames decoded (rows out of the video sources).
    pub video_frames: u64,
    /// CAN frames read.
    pub can_frames: u64,
    /// Quarantined problems so far.
    pub issues: u64,
    /// Seconds of drive read (what the rows' times span, per drive; committed drives and those
    /// in flight).
    pub drive_s: f64,
}

impl RunProgress {
    /// Counters for a new run.
    pub fn new() -> Arc<Self> {
        Arc::default()
    }

    /// The run's drives are known: `n` of them, `bytes` of input in all.
    pub fn set_total(&self, n: u64, bytes: u64) {
        self.drives_total.store(n, Ordering::Relaxed);
        self.bytes_total.store(bytes, Ordering::Relaxed);
    }

    /// A worker took drive `seq`, of `bytes` of input.
    pub fn taken(&self, seq: u64, bytes: u64) {
        self.open.lock().expect("progress").entry(seq).or_default().bytes = bytes;
    }

    /// A source of drive `seq` emitted `batch`.
    pub fn rows(&self, kind: Rows, seq: u64, batch: &RecordBatch) {
        let n = batch.num_rows() as u64;
        match kind {
            Rows::VideoFrames => self.video_frames.fetch_add(n, Ordering::Relaxed),
            Rows::CanFrames => self.can_frames.fetch_add(n, Ordering::Relaxed),
            Rows::Other => return,
        };
        let Some(t) = batch.column_by_name("time").and_then(|c| c.as_primitive_opt::<TimestampNanosecondType>()) else {
            return;
        };
        // Rows come in time order within a file; the first and last valid ones bound the batch.
        let valid = |i: &usize| t.is_valid(*i);
        let (Some(a), Some(b)) = ((0..t.len()).find(valid), (0..t.len()).rev().find(valid)) else { return };
        let (lo, hi) = (t.value(a).min(t.value(b)), t.value(a).max(t.value(b)));
        let mut open = self.open.lock().expect("progress");
        let d = open.entry(seq).or_default();
        d.span = Some(d.span.map_or((lo, hi), |(l, h)| (l.min(lo), h.max(hi))));
    }

    /// A problem was quarantined.
    pub fn issue(&self) {
        self.issues.fetch_add(1, Ordering::Relaxed);
    }

    /// Drive `seq` is committed on this worker.
    pub fn drive_done(&self, seq: u64) {
        let d = self.open.lock().expect("progress").remove(&seq).unwrap_or_default();
        self.drives_done.fetch_add(1, Ordering::Relaxed);
        self.bytes_done.fetch_add(d.bytes, Ordering::Relaxed);
        if let Some((lo, hi)) = d.span {
            self.drive_ns_done.fetch_add(hi - lo, Ordering::Relaxed);
        }
    }

    /// The run is over (the display stops).
    pub fn finish(&self) {
        self.finished.store(true, Ordering::Relaxed);
    }

    /// Whether [`Self::finish`] was called.
    pub fn is_finished(&self) -> bool {
        self.finished.load(Ordering::Relaxed)
    }

    /// The counters now.
    pub fn snapshot(&self) -> Snapshot {
        let r = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let open: i64 = self.open.lock().expect("progress").values().filter_map(|d| d.span).map(|(l, h)| h - l).sum();
        Snapshot {
            drives_total: r(&self.drives_total),
            drives_done: r(&self.drives_done),
            bytes_total: r(&self.bytes_total),
            bytes_done: r(&self.bytes_done),
            video_frames: r(&self.video_frames),
            can_frames: r(&self.can_frames),
            issues: r(&self.issues),
            drive_s: (self.drive_ns_done.load(Ordering::Relaxed) + open) as f64 / 1e9,
        }
    }
}

/// Rates over a run, from a snapshot and the time since the start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rates {
    /// Video frames decoded per second of wall time.
    pub video_fps: f64,
    /// CAN frames read per second.
    pub can_fps: f64,
    /// Seconds of drive read per second of wall time.
    pub real_time: f64,
    /// Seconds left, from the input bytes committed so far (none before the first drive).
    pub eta_s: Option<f64>,
}

impl Snapshot {
    /// The rates after `elapsed`.
    pub fn rates(&self, elapsed: Duration) -> Rates {
        let s = elapsed.as_secs_f64().max(1e-3);
        let eta_s = (self.bytes_done > 0 && self.bytes_total >= self.bytes_done)
            .then(|| (self.bytes_total - self.bytes_done) as f64 * s / self.bytes_done as f64);
        Rates {
            video_fps: self.video_frames as f64 / s,
            can_fps: self.can_frames as f64 / s,
            real_time: self.drive_s / s,
            eta_s,
        }
    }

    /// One line: drives, rates, ETA, quarantined.
    pub fn line(&self, elapsed: Duration) -> String {
        let r = self.rates(elapsed);
        let eta = r.eta_s.map_or("-".to_string(), |s| clock(Duration::from_secs_f64(s)));
        format!(
            "{}/{} drives, {:.0} frames/s, {:.0} CAN frames/s, {:.1}x real time, ETA {eta}, {} quarantined",
            self.drives_done, self.drives_total, r.video_fps, r.can_fps, r.real_time, self.issues
        )
    }
}

/// `h:mm:ss`.
pub fn clock(d: Duration) -> String {
    let s = d.as_secs();
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// How a run shows its progress.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Display {
    /// Live bars on standard error (a terminal).
    Bars,
    /// A `tracing` event (target `dashflow::run::progress`, level info) every `interval`.
    Log {
        /// Time between two lines.
        interval: Duration,
        /// The counters as fields of the event (for JSON logs), not only in its message.
        fields: bool,
    },
    /// Nothing.
    Quiet,
}

/// Shows `progress` on a thread of its own until [`RunProgress::finish`]; join the handle
/// before printing anything else (the bars are cleared first).
pub fn spawn(progress: Arc<RunProgress>, display: Display) -> Option<std::thread::JoinHandle<()>> {
    let start = Instant::now();
    let body: Box<dyn FnOnce() + Send> = match display {
        Display::Quiet => return None,
        Display::Bars => Box::new(move || bars(&progress, start)),
        Display::Log { interval, fields } => Box::new(move || log_lines(&progress, start, interval, fields)),
    };
    std::thread::Builder::new().name("dashflow-progress".into()).spawn(body).ok()
}

/// Waits up to `d` for the run to finish; whether it has.
fn wait(progress: &RunProgress, d: Duration) -> bool {
    let until = Instant::now() + d;
    while Instant::now() < until {
        if progress.is_finished() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50).min(d));
    }
    progress.is_finished()
}

fn bars(progress: &RunProgress, start: Instant) {
    use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
    let bar = ProgressBar::with_draw_target(Some(0), ProgressDrawTarget::stderr_with_hz(5));
    // Two short lines, so that an 80-column terminal shows them whole.
    let style = ProgressStyle::with_template("{prefix} [{bar:20}] {pos}/{len} drives\n  {wide_msg}")
        .expect("template")
        .progress_chars("=> ");
    bar.set_style(style);
    loop {
        let done = wait(progress, Duration::from_millis(200));
        let s = progress.snapshot();
        let elapsed = start.elapsed();
        let r = s.rates(elapsed);
        bar.set_length(s.drives_total);
        bar.set_position(s.drives_done);
        bar.set_prefix(clock(elapsed));
        bar.set_message(format!(
            "{:.0} frames/s  {:.0} CAN/s  {:.1}x real time  ETA {}  quarantined {}",
            r.video_fps,
            r.can_fps,
            r.real_time,
            r.eta_s.map_or("-".into(), |e| clock(Duration::from_secs_f64(e))),
            s.issues,
        ));
        if done {
            break;
        }
    }
    bar.finish_and_clear();
}

fn log_lines(progress: &RunProgress, start: Instant, interval: Duration, fields: bool) {
    while !wait(progress, interval) {
        let s = progress.snapshot();
        let r = s.rates(start.elapsed());
        if !fields {
            tracing::info!(target: TARGET, "{}", s.line(start.elapsed()));
            continue;
        }
        tracing::info!(
            target: TARGET,
            drives_done = s.drives_done,
            drives_total = s.drives_total,
            video_frames = s.video_frames,
            can_frames = s.can_frames,
            frames_per_s = (r.video_fps * 10.0).round() / 10.0,
            can_frames_per_s = r.can_fps.round(),
            real_time = (r.real_time * 100.0).round() / 100.0,
            eta_s = r.eta_s.map(f64::round),
            quarantined = s.issues,
            "{}",
            s.line(start.elapsed())
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::TimestampNanosecondArray;
    use arrow::datatypes::{DataType, Field, Schema, TimeUnit};

    fn times(t: &[Option<i64>]) -> RecordBatch {
        let schema = Schema::new(vec![Field::new("time", DataType::Timestamp(TimeUnit::Nanosecond, None), true)]);
        RecordBatch::try_new(Arc::new(schema), vec![Arc::new(TimestampNanosecondArray::from(t.to_vec()))]).unwrap()
    }

    #[test]
    fn counts_rows_spans_and_committed_bytes() {
        let p = RunProgress::new();
        p.set_total(2, 300);
        p.taken(0, 100);
        p.taken(1, 200);
        p.rows(Rows::VideoFrames, 0, &times(&[None, Some(1_000_000_000), Some(2_000_000_000)]));
        p.rows(Rows::CanFrames, 0, &times(&[Some(500_000_000), Some(4_000_000_000)]));
        p.rows(Rows::Other, 0, &times(&[Some(0), Some(100_000_000_000)]));
        p.rows(Rows::VideoFrames, 1, &times(&[Some(0), Some(1)]));
        p.issue();
        let s = p.snapshot();
        assert_eq!((s.video_frames, s.can_frames, s.issues, s.drives_done), (5, 2, 1, 0));
        assert_eq!(s.rates(Duration::from_secs(1)).eta_s, None, "no drive done: no ETA");
        p.drive_done(0);
        let s = p.snapshot();
        assert_eq!((s.drives_done, s.bytes_done), (1, 100));
        // 0.5 s to 4 s: both sources' rows, not the other table's; and drive 1's 1 ns in flight.
        assert!((s.drive_s - 3.5).abs() < 1e-6, "{s:?}");
        let r = s.rates(Duration::from_secs(2));
        assert_eq!(r.eta_s, Some(4.0), "200 bytes left at 50 bytes/s");
        assert!((r.real_time - 1.75).abs() < 1e-6);
        assert!(
            s.line(Duration::from_secs(2))
                .starts_with("1/2 drives, 2 frames/s, 1 CAN frames/s, 1.8x real time, ETA 0:00:04, 1 quarantined"),
            "{}",
            s.line(Duration::from_secs(2))
        );
    }

    #[test]
    fn the_table_kinds_counted() {
        assert_eq!(Rows::of_table(TableKind::VideoFrames), Rows::VideoFrames);
        assert_eq!(Rows::of_table(TableKind::VideoFramesEncoded), Rows::VideoFrames);
        assert_eq!(Rows::of_table(TableKind::CanFrames), Rows::CanFrames);
        assert_eq!(Rows::of_table(TableKind::Events), Rows::Other);
    }

    #[test]
    fn the_display_thread_stops_when_the_run_finishes() {
        let p = RunProgress::new();
        let h = spawn(p.clone(), Display::Log { interval: Duration::from_millis(10), fields: true }).unwrap();
        std::thread::sleep(Duration::from_millis(30));
        p.finish();
        h.join().unwrap();
        assert!(spawn(p, Display::Quiet).is_none());
    }
}
