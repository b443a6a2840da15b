//! `can_read`: streams each drive's CAN logs (strym CSV or candump) as batches of raw frames.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;

use serde::Deserialize;

use super::StageKind;
use crate::can::reader::{LogFormat, LogReader, ReadError};
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::domain::schema::TableKind;
use crate::stage::{
    Counter, DriveCtx, Instance, Issue, Out, Port, Progress, Reason, Report, Source, Stage, StageCounts, WorkerCtx,
};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "can_read",
    inputs: &[],
    parse,
    keys: super::keys_of::<CanReadSpec>,
    counters: &[&FRAMES, &CAN_LOGS, &BAD_LINES, &REPAIRED_LINES],
};

/// CAN frames read.
pub static FRAMES: Counter = Counter { name: "frames", about: "CAN frames read" };
/// CAN logs read (to their end or to an error).
pub static CAN_LOGS: Counter = Counter { name: "can_logs", about: "CAN logs read" };
/// Lines of CAN logs skipped.
pub static BAD_LINES: Counter = Counter { name: "bad_lines", about: "lines of CAN logs skipped" };
/// Lines of CAN logs repaired.
pub static REPAIRED_LINES: Counter =
    Counter { name: "repaired_lines", about: "lines of CAN logs repaired (short payloads padded)" };

/// `can_read` configuration.
#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CanReadSpec {
    /// Globs of the CAN logs in a drive folder (default: the `drives.can` globs).
    #[serde(default)]
    pub files: Vec<String>,
    /// Log format, or `auto` to detect per file.
    #[serde(default = "auto")]
    pub format: LogFormat,
    /// Frames per batch.
    #[serde(default = "default_batch_rows")]
    pub batch_rows: usize,
    /// A CSV payload shorter than its line's length field: `reject` (a malformed line, the
    /// default) or `pad_leading_zeros` (an export that wrote payloads as numbers drops their
    /// leading zero bytes: padded back, and counted).
    #[serde(default)]
    pub short_payloads: ShortPayloads,
}

/// What to do with a payload shorter than its length field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ShortPayloads {
    /// Skip the line as malformed.
    #[default]
    Reject,
    /// Left-pad it with zero bytes, and count it.
    PadLeadingZeros,
}

fn auto() -> LogFormat {
    LogFormat::Auto
}
/// Frames per batch: small enough that a batch and its decoded values stay in cache (measured
/// with `dashflow bench-decode`: 16k frames beat 4k and 128k).
pub const DEFAULT_BATCH_ROWS: usize = 1 << 14;

fn default_batch_rows() -> usize {
    DEFAULT_BATCH_ROWS
}

fn parse(node: &Node, ctx: &mut Ctx<'_>, _inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: CanReadSpec = stage_config(node, ctx.problems)?;
    let mut ok = true;
    for g in &spec.files {
        if let Err(e) = globset::Glob::new(g) {
            ctx.problems.at(node.get("files").map_or(node.pos, |(k, _)| k.pos), format!("bad glob `{g}`: {e}"));
            ok = false;
        }
    }
    if spec.batch_rows == 0 {
        ctx.problems.at(super::pos_of(node, "batch_rows"), "`batch_rows` must be at least 1");
        ok = false;
    }
    let globs = super::globs_or(&spec.files, &ctx.drives.can);
    ok.then(|| Arc::new(CanRead::new(spec, globs)) as Arc<dyn Stage>)
}

/// The validated stage.
#[derive(Debug)]
pub struct CanRead {
    spec: CanReadSpec,
    globs: Vec<String>,
    ports: [Port; 1],
}

impl CanRead {
    /// The stage for `spec`, reading the files of a drive matching `globs`.
    pub fn new(spec: CanReadSpec, globs: Vec<String>) -> Self {
        Self { spec, globs, ports: [Port::new("frames", TableKind::CanFrames, crate::can::frames_schema())] }
    }
}

impl Stage for CanRead {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn report(&self, c: &StageCounts<'_>) -> Report {
        let mut r = Report::default();
        let (frames, logs, bad, repaired) =
            (c.get(&FRAMES), c.get(&CAN_LOGS), c.get(&BAD_LINES), c.get(&REPAIRED_LINES));
        for (counter, n) in [(&FRAMES, frames), (&CAN_LOGS, logs), (&BAD_LINES, bad), (&REPAIRED_LINES, repaired)] {
            r.field(counter.name, n);
        }
        if logs > 0 {
            r.line(format!("CAN frames:  {frames} from {logs} logs"));
            r.line(format!("bad lines:   {bad}"));
            if repaired > 0 {
                r.line(format!("repaired:    {repaired} lines (short payloads padded)"));
            }
        }
        r
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Source(Box::new(CanSource {
            globs: crate::run::drive::globset(&self.globs).expect("validated globs"),
            format: self.spec.format,
            batch_rows: self.spec.batch_rows,
            pad: self.spec.short_payloads == ShortPayloads::PadLeadingZeros,
            files: VecDeque::new(),
            current: None,
        }))
    }
}

/// One worker's `can_read`: a drive's logs one after the other.
struct CanSource {
    globs: globset::GlobSet,
    format: LogFormat,
    batch_rows: usize,
    pad: bool,
    files: VecDeque<PathBuf>,
    current: Option<LogReader>,
}

impl Source for CanSource {
    fn start_drive(&mut self, drive: &DriveCtx, out: &mut Out) {
        self.current = None;
        self.files = super::source_files(drive, &self.globs, Reason::NoCanLogFiles, "can_log", out).into();
    }

    fn poll(&mut self, drive: &DriveCtx, budget: usize, out: &mut Out) -> Progress {
        let mut emitted = 0;
        while emitted < budget {
            let Some(reader) = self.current.as_mut() else {
                let Some(path) = self.files.pop_front() else { return Progress::Done };
                match LogReader::open(&path, self.format, self.batch_rows) {
                    Ok(r) => self.current = Some(r.pad_short_payloads(self.pad)),
                    Err(e) => out.issue(Issue::new(drive, e.code(), e.to_string()).file(&path)),
                }
                continue;
            };
            match reader.next_batch() {
                Ok(Some(b)) => {
                    out.batch(0, b);
                    emitted += 1;
                }
                Ok(None) => finish(drive, self.current.take().expect("open"), None, out),
                Err(e) => finish(drive, self.current.take().expect("open"), Some(e), out),
            }
        }
        if self.current.is_none() && self.files.is_empty() { Progress::Done } else { Progress::More }
    }
}

/// Statistics and issues of a log read to its end (or to an error, which ends the file).
fn finish(drive: &DriveCtx, reader: LogReader, error: Option<ReadError>, out: &mut Out) {
    let rep = reader.report();
    let path = reader.path();
    out.count(&FRAMES, rep.frames as i64);
    out.count(&CAN_LOGS, 1);
    if rep.bad_lines > 0 {
        out.count(&BAD_LINES, rep.bad_lines as i64);
        out.issue(Issue::new(drive, Reason::MalformedLines, rep.bad_summary()).file(path).bad_lines(rep.bad_lines));
    }
    if rep.repaired_lines > 0 {
        out.count(&REPAIRED_LINES, rep.repaired_lines as i64);
        let msg = format!(
            "{} lines had a payload shorter than their length field; left-padded with zero bytes (short_payloads: pad_leading_zeros)",
            rep.repaired_lines
        );
        out.issue(Issue::new(drive, Reason::RepairedLines, msg).file(path).bad_lines(rep.repaired_lines));
    }
    if let Some(e) = error {
        out.fault(Issue::new(drive, e.code(), format!("{e} (frames before it are kept)")).file(path));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::harness::{run_source, stat};

    fn stage() -> CanRead {
        let spec = CanReadSpec {
            files: Vec::new(),
            format: LogFormat::Auto,
            batch_rows: 100,
            short_payloads: ShortPayloads::Reject,
        };
        CanRead::new(spec, vec!["*.csv".into(), "*.log".into()])
    }

    #[test]
    fn reads_every_log_of_a_drive_in_batches_and_reports_bad_lines() {
        let tmp = tempfile::tempdir().unwrap();
        let mut text = String::from("Time,Bus,MessageID,Message,MessageLength\n");
        for i in 0..250 {
            text.push_str(&format!("{}.0,0,{},0102,2\n", 1000 + i, 100 + i % 3));
        }
        text.push_str("garbage line\n");
        std::fs::write(tmp.path().join("a.csv"), &text).unwrap();
        std::fs::write(tmp.path().join("b.log"), "(1000.000000) can0 064#0102\n(1000.100000) can0 064#03\n").unwrap();
        std::fs::write(tmp.path().join("notes.txt"), "not matched").unwrap();
        let out = run_source(&stage(), &DriveCtx::new(0, "d", tmp.path()), 1);
        let rows: Vec<usize> = out.batches.iter().map(|(_, b)| b.num_rows()).collect();
        assert_eq!(rows, vec![100, 100, 50, 2]);
        assert_eq!(stat(&out, &FRAMES), 252);
        assert_eq!(stat(&out, &CAN_LOGS), 2);
        assert_eq!(out.issues.len(), 1, "{:?}", out.issues);
        assert_eq!(out.issues[0].reason, Reason::MalformedLines);
        assert_eq!(out.issues[0].bad_lines, Some(1));
        // Malformed lines do not make the file's rows suspect: no fault downstream.
        assert!(out.faults.is_empty());
    }

    #[test]
    fn a_drive_without_logs_is_reported() {
        let tmp = tempfile::tempdir().unwrap();
        let out = run_source(&stage(), &DriveCtx::new(0, "d", tmp.path()), 4);
        assert!(out.batches.is_empty());
        assert_eq!(out.issues[0].reason, Reason::NoCanLogFiles);
    }

    #[test]
    fn things_named_like_logs_that_are_not_files_are_reported_not_skipped() {
        let tmp = tempfile::tempdir().unwrap();
        let d = tmp.path();
        std::fs::write(d.join("good.csv"), "Time,Bus,MessageID,Message,MessageLength\n1.0,0,180,0011,2\n").unwrap();
        std::os::unix::fs::symlink(d.join("nowhere.csv"), d.join("dangling.csv")).unwrap();
        std::fs::create_dir(d.join("folder.csv")).unwrap();
        assert!(std::process::Command::new("mkfifo").arg(d.join("pipe.csv")).status().unwrap().success());
        let out = run_source(&stage(), &DriveCtx::new(0, "d", d), 4);
        assert_eq!(stat(&out, &FRAMES), 1);
        let mut said: Vec<(String, String)> = out
            .issues
            .iter()
            .map(|i| {
                (
                    std::path::Path::new(i.file.as_deref().unwrap())
                        .file_name()
                        .unwrap()
                        .to_string_lossy()
                        .into_owned(),
                    i.message.clone(),
                )
            })
            .collect();
        said.sort();
        assert_eq!(
            said,
            [
                ("dangling.csv".to_string(), "named like a can_log but a symbolic link to nothing".to_string()),
                ("folder.csv".to_string(), "named like a can_log but a folder, not a file".to_string()),
                ("pipe.csv".to_string(), "named like a can_log but a FIFO (named pipe), not a file".to_string()),
            ]
        );
        assert!(out.issues.iter().all(|i| i.reason == Reason::IoError));
    }
}
