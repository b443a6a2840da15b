//! The engine: the only timely / differential code. A validated pipeline becomes one timely
//! dataflow per worker, every stage wrapped generically ([`operators`]). Drives are handed to
//! workers as they become free (largest first) by worker 0 of process 0, through a small
//! dispatch dataflow; each drive is one timestamp, and its lifecycle (start, end, commit) is
//! carried on the streams themselves, so a worker commits a drive as soon as it is done there.
//! Run statistics are kept as a differential collection that updates as drives complete.

pub mod operators;
pub mod stats;
#[cfg(test)]
mod tests;

use std::cell::{Cell, RefCell};
use std::collections::{BTreeMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::rc::Rc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use differential_dataflow::AsCollection;
use differential_dataflow::operators::CountTotal;
use timely::dataflow::InputHandleVec;
use timely::dataflow::channels::pact::Pipeline as Pact;
use timely::dataflow::operators::generic::Operator;
use timely::dataflow::operators::vec::Input;
use timely::dataflow::operators::vec::Map;
use timely::dataflow::operators::{Concatenate, Exchange, Inspect, Probe};

use crate::plan::Pipeline;
use crate::run::drive::{self, DriveTask};
use crate::run::manifest;
use crate::stage::{CoreBudget, Counts, InputMode, Instance, Issue, Report, StatKey, StopFlag, WorkerCtx};
use operators::{DriveDone, Gate, Msg, Outcome};

/// Drives a worker holds at once, by default. A worker is one thread, so a second drive adds
/// no parallelism, and a drive held by a busy worker is one an idle worker cannot take; the
/// hand-out is then largest-first onto whichever worker is free.
pub const DRIVES_IN_FLIGHT: usize = 1;

/// How to run: worker threads and, for cluster mode, processes.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Worker threads in this process.
    pub workers: usize,
    /// Number of processes (1 for a single machine).
    pub processes: usize,
    /// This process's index, 0-based.
    pub process: usize,
    /// `host:port` of every process, in process order (cluster mode).
    pub hosts: Vec<String>,
    /// Cores of this process that the run's threads share (default: all of them).
    pub cores: Option<usize>,
    /// Drives a worker holds at once (default [`DRIVES_IN_FLIGHT`]): with more, the small
    /// inputs of the next drive are read while the current one still streams, in the same
    /// thread.
    pub drives_in_flight: usize,
    /// Live counters the run updates (drives taken and committed, rows read, issues), for a
    /// progress display; none by default.
    pub progress: Option<Arc<crate::run::progress::RunProgress>>,
    /// How the manifest of committed drives is used (`OUT/_manifest/`): by default a drive
    /// committed with the same inputs and configuration is skipped; `None` runs every drive
    /// and records nothing.
    pub manifest: Option<manifest::Options>,
    /// Only drives for which this says yes are considered (watch mode: drives complete on
    /// disk); the others are neither run nor removed.
    pub ready: Option<DriveFilter>,
    /// Set to stop the run: no more drives are handed out, drives in flight are abandoned.
    pub stop: StopFlag,
    /// When another run holds the output's lock: wait for it (else the run fails at once with
    /// [`EngineError::Busy`]).
    pub wait_for_lock: bool,
}

/// Which drives a run considers (watch mode: those complete on disk).
#[derive(Clone)]
pub struct DriveFilter(pub Arc<dyn Fn(&DriveTask) -> bool + Send + Sync>);

impl std::fmt::Debug for DriveFilter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("DriveFilter")
    }
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            workers: 1,
            processes: 1,
            process: 0,
            hosts: Vec::new(),
            cores: None,
            drives_in_flight: DRIVES_IN_FLIGHT,
            progress: None,
            manifest: Some(manifest::Options::default()),
            ready: None,
            stop: StopFlag::default(),
            wait_for_lock: false,
        }
    }
}

/// The end-of-run report (complete on process 0).
#[derive(Debug, Clone, Default)]
pub struct Summary {
    /// Drives found.
    pub drives: u64,
    /// The stages' counts.
    pub counts: Counts,
    /// What each stage said of its counts ([`crate::stage::Stage::report`]), in pipeline order.
    pub reports: Vec<Report>,
    /// Rows and part files committed per table.
    pub tables: BTreeMap<String, (i64, i64)>,
    /// Every quarantined problem, sorted by drive.
    pub issues: Vec<Issue>,
    /// Wall time of the run.
    pub wall: Duration,
    /// Warnings from validation (DBC constructs not decoded, ...) and discovery.
    pub warnings: Vec<String>,
    /// What stages did after the run (`described OUT/frames/_dataset.json`).
    pub notes: Vec<String>,
    /// What the run did against the manifest of committed drives.
    pub incremental: Incremental,
}

/// What a run did with the drives found, against the manifest of committed drives.
#[derive(Debug, Clone, Default)]
pub struct Incremental {
    /// Drives run, by why (`new`, `inputs changed`, `configuration changed`, ...).
    pub run: BTreeMap<&'static str, usize>,
    /// Drives skipped: committed before, inputs and configuration unchanged.
    pub skipped: usize,
    /// New or changed drives that `--only-failed` left for a later run.
    pub pending: usize,
    /// Drives whose input files are gone and whose output was removed.
    pub removed: Vec<String>,
    /// Drives whose input files are gone and whose output was kept (`--keep-missing`).
    pub kept_missing: Vec<String>,
    /// Drives this run committed (those quarantined whole included).
    pub committed: usize,
    /// Committed drives of which nothing but quarantine rows reached the output.
    pub quarantined: Vec<String>,
    /// Drives left to do: abandoned on a stop, failed to commit, or never handed out.
    pub left: Vec<String>,
    /// The run was asked to stop (SIGINT / SIGTERM).
    pub stopped: bool,
}

impl Incremental {
    /// Drives run.
    pub fn ran(&self) -> usize {
        self.run.values().sum()
    }

    fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "run": self.run,
            "skipped": self.skipped,
            "pending": self.pending,
            "removed": self.removed,
            "kept_missing": self.kept_missing,
            "committed": self.committed,
            "quarantined": self.quarantined,
            "left": self.left,
            "stopped": self.stopped,
        })
    }
}

impl Summary {
    /// Rows written over all tables.
    pub fn rows_written(&self) -> i64 {
        self.tables.values().map(|(rows, _)| *rows).sum()
    }

    /// The exit status of `dashflow run` for this summary: [`EXIT_OK`] when every drive handed
    /// out was committed with some of its data, [`EXIT_STOPPED`] after a stop, else
    /// [`EXIT_DRIVES_FAILED`] (drives left uncommitted, or quarantined whole).
    pub fn exit_status(&self) -> u8 {
        let inc = &self.incremental;
        if inc.stopped {
            EXIT_STOPPED
        } else if !inc.left.is_empty() || !inc.quarantined.is_empty() {
            EXIT_DRIVES_FAILED
        } else {
            EXIT_OK
        }
    }
}

/// `dashflow run`: every drive handed out was committed.
pub const EXIT_OK: u8 = 0;
/// `dashflow run`: some drives were not committed (a rerun does them), or were quarantined
/// whole; or the run failed.
pub const EXIT_DRIVES_FAILED: u8 = 1;
/// `dashflow run`: the pipeline (or the command line) is invalid; nothing ran.
pub const EXIT_INVALID: u8 = 2;
/// `dashflow run`: another run holds the output; nothing ran.
pub const EXIT_BUSY: u8 = 3;
/// `dashflow run`: stopped by SIGINT or SIGTERM; committed drives stay.
pub const EXIT_STOPPED: u8 = 130;

impl Summary {
    /// The summary as JSON (written to `OUT/_dashflow_summary.json`).
    pub fn to_json(&self) -> serde_json::Value {
        let rows: BTreeMap<&str, i64> = self.tables.iter().map(|(k, v)| (k.as_str(), v.0)).collect();
        let files: BTreeMap<&str, i64> = self.tables.iter().map(|(k, v)| (k.as_str(), v.1)).collect();
        let mut json = serde_json::Map::new();
        for r in &self.reports {
            crate::stage::merge_json(&mut json, r.json.clone());
        }
        let own = serde_json::json!({
            "drives": self.drives,
            "incremental": self.incremental.to_json(),
            "rows": rows,
            "files": files,
            "issues": self.issues,
            "warnings": self.warnings,
            "notes": self.notes,
            "wall_s": self.wall.as_secs_f64(),
            "rows_per_s": if self.wall.as_secs_f64() > 0.0 { self.rows_written() as f64 / self.wall.as_secs_f64() } else { 0.0 },
        });
        let serde_json::Value::Object(own) = own else { unreachable!("an object") };
        json.extend(own);
        serde_json::Value::Object(json)
    }
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.write_drives(f)?;
        for (t, (rows, files)) in &self.tables {
            writeln!(f, "rows:        {t}: {rows} ({files} files)")?;
        }
        for line in self.reports.iter().flat_map(|r| &r.lines) {
            writeln!(f, "{line}")?;
        }
        self.write_problems(f)?;
        let secs = self.wall.as_secs_f64();
        let rate = if secs > 0.0 { self.rows_written() as f64 / secs } else { 0.0 };
        write!(f, "wall time:   {secs:.3} s ({rate:.0} rows/s written)")
    }
}

impl Summary {
    /// The drives: found, run, skipped, gone; quarantined whole; stopped or left.
    fn write_drives(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let inc = &self.incremental;
        let mut line = format!("drives:      {} found", self.drives);
        let why: Vec<String> = inc.run.iter().map(|(w, n)| format!("{n} {w}")).collect();
        let why = if why.is_empty() { String::new() } else { format!(" ({})", why.join(", ")) };
        line += &format!(": {} run{why}, {} unchanged (skipped)", inc.ran(), inc.skipped);
        if inc.pending > 0 {
            line += &format!(", {} new or changed left for a full run", inc.pending);
        }
        if !inc.removed.is_empty() {
            line += &format!(", {} gone (output removed)", inc.removed.len());
        }
        if !inc.kept_missing.is_empty() {
            line += &format!(", {} gone (output kept)", inc.kept_missing.len());
        }
        writeln!(f, "{line}")?;
        if !inc.quarantined.is_empty() {
            let names: Vec<&str> = inc.quarantined.iter().take(10).map(String::as_str).collect();
            let n = inc.quarantined.len();
            let more = if n > 10 { format!(" and {} more", n - 10) } else { String::new() };
            writeln!(
                f,
                "failed:      {n} drives quarantined whole (no rows but quarantine rows): {}{more}",
                names.join(", ")
            )?;
        }
        if inc.stopped || !inc.left.is_empty() {
            let names: Vec<&str> = inc.left.iter().take(10).map(String::as_str).collect();
            let more = if inc.left.len() > 10 { format!(" and {} more", inc.left.len() - 10) } else { String::new() };
            let what = if inc.stopped { "stopped:     asked to stop; " } else { "left:        " };
            writeln!(
                f,
                "{what}{} drives committed, {} left to do (a rerun does them): {}{more}",
                inc.committed,
                inc.left.len(),
                names.join(", ")
            )?;
        }
        Ok(())
    }

    /// What was quarantined, notes and warnings.
    fn write_problems(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "quarantined: {}", self.issues.len())?;
        for i in self.issues.iter().take(20) {
            let file = i.file.as_deref().map(|p| format!(" {p}")).unwrap_or_default();
            writeln!(f, "  drive {}{file}: [{}] {}: {}", i.drive, i.stage, i.reason, i.message)?;
        }
        if self.issues.len() > 20 {
            writeln!(f, "  ... {} more in the quarantine table", self.issues.len() - 20)?;
        }
        for n in &self.notes {
            writeln!(f, "{n}")?;
        }
        for w in &self.warnings {
            writeln!(f, "warning: {w}")?;
        }
        Ok(())
    }
}

/// Errors that stop a run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EngineError {
    /// The drives could not be listed, or two of them have one id.
    #[error(transparent)]
    Discover(#[from] drive::DiscoverError),
    /// The output folder or the run summary could not be written.
    #[error("cannot write {path}: {source}")]
    Output {
        /// The path.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// Timely could not start (bad host file, port in use, ...).
    #[error("cannot start workers: {0}")]
    Start(String),
    /// A worker panicked.
    #[error("a worker failed: {0}")]
    Worker(String),
    /// Another run is writing the output (or its lock cannot be taken).
    #[error(transparent)]
    Busy(#[from] crate::run::commit::LockError),
}

/// Runs a pipeline to completion. Every process of a cluster calls this with the same
/// pipeline; process 0 discovers the drives, hands them out and returns the summary.
// long: the run's phases in order (the output lock, drives and manifest, the timely cluster,
// the summary, the work after the last drive); each is short, and they share the lock guard and
// the state the workers fill.
pub fn run(pipeline: Arc<Pipeline>, opts: &RunOptions) -> Result<Summary, EngineError> {
    let start = Instant::now();
    for w in &pipeline.warnings {
        tracing::warn!("{w}");
    }
    std::fs::create_dir_all(&pipeline.output)
        .map_err(|source| EngineError::Output { path: pipeline.output.clone(), source })?;
    // Process 0 holds the output for the whole run: a second run on it refuses or waits, and
    // what a killed run left is known to be no one's once the lock is taken.
    let _lock = if opts.process == 0 {
        Some(crate::run::commit::lock_output(&pipeline.output, opts.wait_for_lock)?)
    } else {
        None
    };
    let (tasks, mut warnings, mut incremental, before) = if opts.process == 0 {
        let (found, warnings) = drive::discover_spec(&pipeline.drives)?;
        // Process 0 hands out every drive, so nothing is written before this.
        let removed = crate::run::commit::clean_leftovers(&pipeline.output)
            .map_err(|source| EngineError::Output { path: pipeline.output.clone(), source })?;
        for r in removed {
            tracing::info!("removed {} left by an interrupted run", r.display());
        }
        let s = select_drives(&pipeline, opts, found, warnings)?;
        (s.tasks, s.warnings, s.incremental, s.before)
    } else {
        (Vec::new(), Vec::new(), Incremental::default(), None)
    };
    let n_found = tasks.len() as u64 + incremental.skipped as u64 + incremental.pending as u64;
    if let Some(p) = &opts.progress
        && opts.process == 0
    {
        p.set_total(tasks.len() as u64, tasks.iter().map(|t| t.bytes).sum());
    }
    let pipeline_output = pipeline.output.clone();
    let queue = Arc::new(Mutex::new(VecDeque::from(tasks)));
    let cores = opts.cores.unwrap_or_else(|| CoreBudget::default().cores());
    let cores = Arc::new(CoreBudget::for_workers(cores, opts.workers));
    let stats: Arc<Mutex<BTreeMap<(StatKey, i64), i64>>> = Arc::default();
    let issues: Arc<Mutex<Vec<Issue>>> = Arc::default();

    let communication = if opts.processes <= 1 {
        timely::CommunicationConfig::Process(opts.workers.max(1))
    } else {
        timely::CommunicationConfig::Cluster {
            threads: opts.workers.max(1),
            process: opts.process,
            addresses: opts.hosts.clone(),
            report: false,
            zerocopy: false,
        }
    };
    let config = timely::Config { communication, worker: timely::WorkerConfig::default() };
    let ended: Arc<Mutex<Vec<(String, Outcome)>>> = Arc::default();
    let shared = Shared {
        pipeline: pipeline.clone(),
        queue: queue.clone(),
        ended: ended.clone(),
        manifest: opts.manifest.is_some(),
        stop: opts.stop.clone(),
        cores,
        stats: stats.clone(),
        issues: issues.clone(),
        in_flight: opts.drives_in_flight.max(1),
        workers: opts.workers.max(1),
        processes: opts.processes.max(1),
        progress: opts.progress.clone(),
    };
    let guards = timely::execute(config, move |worker| run_worker(worker, &shared)).map_err(EngineError::Start)?;
    for r in guards.join() {
        r.map_err(EngineError::Worker)?;
    }
    warnings.splice(0..0, pipeline.warnings.iter().cloned());
    if opts.process == 0 {
        // Every process's drives: worker 0 gathered their outcomes.
        let ended = ended.lock().expect("ended");
        let with = |o: Outcome| ended.iter().filter(move |(_, e)| *e == o).map(|(d, _)| d.clone());
        incremental.committed = ended.iter().filter(|(_, e)| *e != Outcome::Failed).count();
        incremental.quarantined = with(Outcome::Quarantined).collect();
        incremental.quarantined.sort();
        incremental.left = with(Outcome::Failed).collect();
        incremental.left.extend(queue.lock().expect("queue").drain(..).map(|t| t.id));
        incremental.left.sort();
        incremental.stopped = opts.stop.is_set();
    }
    let mut summary = Summary { drives: n_found, wall: Duration::ZERO, warnings, incremental, ..Default::default() };
    summary.add_counts(&pipeline, &stats.lock().expect("stats"));
    let mut issues = std::mem::take(&mut *issues.lock().expect("issues"));
    issues.sort_by(|a, b| (&a.drive, &a.file, &a.stage).cmp(&(&b.drive, &b.file, &b.stage)));
    summary.issues = issues;
    // Also after a stop: what is computed over the output (descriptions, the LeRobot layout)
    // describes what is committed, never a state older than that.
    if opts.process == 0 {
        for decl in &pipeline.stages {
            match decl.stage.finish_run() {
                Ok(Some(note)) => summary.notes.push(note),
                Ok(None) => {}
                Err(e) => summary.warnings.push(format!("stage `{}`: {e}", decl.id)),
            }
        }
    }
    if let Some(before) = before {
        match update_stats(&pipeline.output, &pipeline.tables, before) {
            Ok(note) => summary.notes.push(note),
            Err(e) => summary.warnings.push(format!("statistics: {e}")),
        }
    }
    summary.wall = start.elapsed();
    if opts.process == 0 {
        let path = pipeline_output.join("_dashflow_summary.json");
        let json = serde_json::to_string_pretty(&summary.to_json()).expect("json");
        std::fs::write(&path, json + "\n").map_err(|source| EngineError::Output { path, source })?;
    }
    Ok(summary)
}

impl Summary {
    /// The run's statistics (each key's total, with its net count in the collection): the
    /// tables' rows and files, the stages' counts and each stage's report of its own.
    fn add_counts(&mut self, pipeline: &Pipeline, stats: &BTreeMap<(StatKey, i64), i64>) {
        for ((k, total), net) in stats {
            if *net > 0 {
                match k {
                    StatKey::Count(k) => {
                        self.counts.0.insert(k.clone(), *total);
                    }
                    StatKey::Rows(t) => self.tables.entry(t.clone()).or_default().0 = *total,
                    StatKey::Files(t) => self.tables.entry(t.clone()).or_default().1 = *total,
                }
            }
        }
        self.warnings.extend(undeclared_counts(pipeline, &self.counts));
        self.reports = pipeline.stages.iter().map(|d| d.stage.report(&self.counts.of(&d.id))).collect();
    }
}

/// A warning for each counter a stage counted that its kind does not declare (a bug of the
/// stage's: its kind's `counters` must list it, so that the registry checks its name).
fn undeclared_counts(pipeline: &Pipeline, counts: &Counts) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for k in counts.0.keys() {
        let kind = pipeline.stages.iter().find(|d| d.id == k.stage).map(|d| d.kind);
        if kind.is_some_and(|kind| kind.counters.iter().any(|c| k.is(c))) {
            continue;
        }
        let w = format!("stage `{}` counted `{}`, which its kind does not declare", k.stage, k.counter);
        if !out.contains(&w) {
            out.push(w);
        }
    }
    out
}

/// The drives this run hands out, against the manifest: new and changed ones (all of them with
/// `--force`, those with quarantine rows with `--only-failed`); the output of drives whose
/// inputs are gone is removed here, and every drive handed out is first marked `started`.
fn select_drives(
    pipeline: &Pipeline,
    opts: &RunOptions,
    found: Vec<DriveTask>,
    mut warnings: Vec<String>,
) -> Result<Selected, EngineError> {
    let found: Vec<DriveTask> = match &opts.ready {
        Some(ready) => found.into_iter().filter(|t| (ready.0)(t)).collect(),
        None => found,
    };
    let mut inc = Incremental::default();
    let Some(mopts) = opts.manifest else {
        inc.run.insert(manifest::Why::New.as_str(), found.len());
        return Ok(Selected { tasks: found, warnings, incremental: inc, before: None });
    };
    let out = &pipeline.output;
    let werr = |path: PathBuf| move |source| EngineError::Output { path, source };
    let (entries, w) = manifest::load(out);
    warnings.extend(w);
    let before = committed_stats(&entries);
    let old: BTreeMap<String, manifest::Entry> = entries
        .iter()
        .filter(|(id, _)| found.iter().any(|t| &t.id == *id))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let d = manifest::decide(out, found, entries, &|id| pipeline.drive_fingerprint(id), mopts);
    warnings.extend(d.warnings);
    for e in d.gone {
        if mopts.keep_missing {
            inc.kept_missing.push(e.drive);
            continue;
        }
        let parts = manifest::remove_drive(out, &e).map_err(werr(out.join(manifest::DIR)))?;
        tracing::info!(drive = %e.drive, partitions = parts.len(), "inputs gone: output removed");
        inc.removed.push(e.drive);
    }
    for e in &d.touched {
        manifest::write(out, e).map_err(werr(out.join(manifest::DIR)))?;
    }
    let mut tasks = Vec::with_capacity(d.run.len());
    for (t, why) in d.run {
        manifest::write(out, &manifest::started(&t, old.get(&t.id), &pipeline.drive_fingerprint(&t.id)))
            .map_err(werr(out.join(manifest::DIR)))?;
        tracing::debug!(drive = %t.id, why = why.as_str(), "to run");
        *inc.run.entry(why.as_str()).or_default() += 1;
        tasks.push(t);
    }
    inc.skipped = d.skipped.len();
    inc.pending = d.pending.len();
    Ok(Selected { tasks, warnings, incremental: inc, before: Some(before) })
}

/// What [`select_drives`] found.
struct Selected {
    tasks: Vec<DriveTask>,
    warnings: Vec<String>,
    incremental: Incremental,
    /// Each committed drive's statistics when the run started (with a manifest).
    before: Option<stats::DriveParts>,
}

/// The statistic parts of the committed entries.
fn committed_stats(entries: &BTreeMap<String, manifest::Entry>) -> stats::DriveParts {
    entries
        .iter()
        .filter(|(_, e)| e.state == manifest::State::Committed)
        .map(|(d, e)| (d.clone(), e.stats.clone()))
        .collect()
}

/// The dataset statistics after the run, from the manifest's parts by differences
/// ([`stats::maintain`]), written to `OUT/_stats/`; returns the summary's note.
fn update_stats(
    out: &std::path::Path,
    tables: &crate::config::TableFormat,
    before: stats::DriveParts,
) -> Result<String, String> {
    let (entries, _) = manifest::load(out);
    let after = committed_stats(&entries);
    let drives = after.len();
    let (rows, changed) = stats::maintain(before, after);
    let path = crate::domain::stats::write(out, &rows)?;
    // A Delta table's description is at its root, wherever that is; the others' in `out`.
    let (delta, local): (BTreeMap<_, _>, BTreeMap<_, _>) =
        crate::domain::stats::by_differences(&rows).into_iter().partition(|(t, _)| tables.delta_location(t).is_some());
    crate::domain::stats::annotate_descriptions(out, local)?;
    for (table, by_differences) in delta {
        let t = tables.delta_table(&table).expect("a Delta table").map_err(|e| e.to_string())?;
        let Some(text) = t.read_file("_dataset.json").map_err(|e| e.to_string())? else { continue };
        let mut v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| format!("{}/_dataset.json: {e}", t.location()))?;
        v["statistics_by_differences"] = by_differences;
        t.put_file("_dataset.json", serde_json::to_string_pretty(&v).expect("json") + "\n")
            .map_err(|e| e.to_string())?;
    }
    Ok(format!(
        "statistics:  {} keys over {drives} drives in {} ({changed} changed by this run)",
        rows.len(),
        path.display()
    ))
}

/// Records a drive that every table committed in the manifest (a kill before this redoes
/// it): written here, or in a cluster (`to_process_0`) handed back as JSON for process 0 to
/// write (its output folder holds the run's state; the other processes' hosts may not share
/// it). Returns how the drive ended.
fn record_drive(pipeline: &Pipeline, task: &DriveTask, d: DriveDone, to_process_0: bool) -> (Outcome, Option<String>) {
    let out = &pipeline.output;
    let config = pipeline.drive_fingerprint(&task.id);
    let failed = |e: &dyn std::fmt::Display| {
        tracing::error!(drive = %task.id, "cannot record the drive in the manifest: {e}; a rerun redoes it");
        (Outcome::Failed, None)
    };
    let e = match manifest::committed(out, task, &config, d.issues, d.stats) {
        Ok(e) => e,
        Err(e) => return failed(&e),
    };
    let quarantined = d.rejected && e.tables.iter().all(|p| p.path.starts_with("quarantine/"));
    let outcome = if quarantined { Outcome::Quarantined } else { Outcome::Committed };
    if to_process_0 {
        return (outcome, Some(serde_json::to_string(&e).expect("an entry is JSON")));
    }
    match manifest::write(out, &e) {
        Ok(()) => (outcome, None),
        Err(e) => failed(&e),
    }
}

/// What every worker of a process shares.
struct Shared {
    pipeline: Arc<Pipeline>,
    /// The drives not yet handed out (filled on process 0 only; served by worker 0).
    queue: Arc<Mutex<VecDeque<DriveTask>>>,
    /// How drives ended, on every process (filled on worker 0 only).
    ended: Arc<Mutex<Vec<(String, Outcome)>>>,
    /// Committed drives are recorded in the manifest.
    manifest: bool,
    stop: StopFlag,
    cores: Arc<CoreBudget>,
    stats: Arc<Mutex<BTreeMap<(StatKey, i64), i64>>>,
    issues: Arc<Mutex<Vec<Issue>>>,
    /// Drives a worker holds at once.
    in_flight: usize,
    /// Worker threads in this process.
    workers: usize,
    /// Processes in the cluster.
    processes: usize,
    progress: Option<Arc<crate::run::progress::RunProgress>>,
}

/// Drives handed to this worker and not yet fed into its dataflow, and the last answer.
#[derive(Default)]
struct Inbox {
    tasks: VecDeque<DriveTask>,
    /// An answer came since the last look.
    answered: bool,
    /// "Not now": no second drive while other workers may still need one.
    later: bool,
    /// The queue ran dry.
    done: bool,
}

/// Worker 0's answer to a request for a drive.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
enum Reply {
    /// The next drive, and how many are left after it (for the core budget).
    Drive(DriveTask, usize),
    /// None now: the drives left are for idle workers; ask again when idle.
    Later,
    /// No drives left.
    Done,
}

// long: the worker's whole dataflow is built inside one `worker.dataflow` scope, whose streams
// cannot leave it, and the loop after it drives that dataflow's input and probe handles.
fn run_worker(worker: &mut timely::worker::Worker, shared: &Shared) {
    let index = worker.index();
    let wctx = WorkerCtx {
        index,
        peers: worker.peers(),
        local: shared.workers,
        cores: shared.cores.clone(),
        stop: shared.stop.clone(),
    };
    let inbox: Rc<RefCell<Inbox>> = Rc::default();
    let in_flight: Rc<Cell<usize>> = Rc::default();
    // The drives this worker holds, by timestamp, for their manifest entries.
    let held: Rc<RefCell<BTreeMap<u64, DriveTask>>> = Rc::default();
    let requests =
        dispatch_dataflow(worker, shared.queue.clone(), inbox.clone(), shared.stop.clone(), shared.cores.clone());
    let mut input: InputHandleVec<u64, DriveTask> = InputHandleVec::new();
    let probe = worker.dataflow::<u64, _, _>(|scope| {
        let drives = scope.input_from(&mut input);
        let in_flight = in_flight.clone();
        let progress = shared.progress.clone();
        let (held, record, to_process_0) = (held.clone(), shared.manifest, shared.processes > 1);
        let pipeline = shared.pipeline.clone();
        let done = move |d: DriveDone| {
            in_flight.set(in_flight.get() - 1);
            if let Some(p) = &progress {
                p.drive_done(d.seq);
            }
            let Some(task) = held.borrow_mut().remove(&d.seq) else { return (Outcome::Failed, None) };
            let (outcome, deferred) = if d.committed && record {
                record_drive(&pipeline, &task, d, to_process_0)
            } else {
                (if d.committed { Outcome::Committed } else { Outcome::Failed }, None)
            };
            crate::run::delta::forget(&task.id);
            if record {
                crate::run::commit::end_reads(&task.dir, &task.files);
            }
            task.unstage();
            // What the drive's stages freed goes back to the kernel, so that memory stays flat
            // over a fleet (see `memory`).
            crate::run::memory::release_free_memory();
            (outcome, deferred)
        };
        let all = build_stages(drives, &shared.pipeline, &wctx, done, shared.progress.clone());
        let out = shared.pipeline.output.clone();
        collect(all, shared.issues.clone(), shared.stats.clone(), shared.ended.clone(), out)
    });
    let (mut input, mut requests) = (Some(input), Some(requests));
    let (mut asked, mut round, mut busy) = (false, 0u64, false);
    // The drives held when the last request was sent.
    let mut asked_with = 0;
    // After a "not now", the number of drives held: ask again only with fewer.
    let mut deferred_at: Option<usize> = None;
    loop {
        let (tasks, answered, later, finished) = {
            let mut b = inbox.borrow_mut();
            let got = (std::mem::take(&mut b.tasks), b.answered, b.later, b.done);
            (b.answered, b.later) = (false, false);
            got
        };
        if answered {
            asked = false;
        }
        if later {
            deferred_at = Some(asked_with);
        }
        if let Some(inp) = input.as_mut() {
            for t in tasks {
                tracing::debug!(worker = index, drive = %t.id, seq = t.seq, "drive taken");
                if let Some(p) = &shared.progress {
                    p.taken(t.seq, t.bytes);
                }
                in_flight.set(in_flight.get() + 1);
                // A drive in object storage is read from its copies in a spool folder.
                let t = t.staged().unwrap_or(t);
                held.borrow_mut().insert(t.seq, t.clone());
                if shared.manifest && t.origin.is_none() {
                    crate::run::commit::begin_reads(&t.dir, &t.files);
                }
                inp.advance_to(t.seq);
                inp.send(t);
            }
            inp.flush();
        }
        if deferred_at.is_some_and(|at| in_flight.get() < at) {
            deferred_at = None;
        }
        if finished {
            if let Some(i) = input.take() {
                i.close();
            }
            if let Some(r) = requests.take() {
                r.close();
            }
        } else if !asked
            && deferred_at.is_none()
            && in_flight.get() < shared.in_flight
            && let Some(r) = requests.as_mut()
        {
            asked_with = in_flight.get();
            r.send((index, asked_with));
            round += 1;
            r.advance_to(round);
            asked = true;
        }
        if (in_flight.get() > 0) != busy {
            busy = !busy;
            shared.cores.set_busy(busy);
        }
        if input.is_none() && probe.done() {
            break;
        }
        crate::run::memory::release_now_and_then();
        worker.step_or_park(Some(Duration::from_millis(20)));
    }
    if busy {
        shared.cores.set_busy(false);
    }
}

/// The dispatch dataflow: a worker with room sends `(worker, drives it holds)`; worker 0
/// answers from the queue. An idle worker always gets the next drive; a second drive to read
/// ahead only while more drives are left than there are workers, so no worker idles while
/// another holds a drive it has not started.
fn dispatch_dataflow(
    worker: &mut timely::worker::Worker,
    queue: Arc<Mutex<VecDeque<DriveTask>>>,
    inbox: Rc<RefCell<Inbox>>,
    stop: StopFlag,
    cores: Arc<CoreBudget>,
) -> InputHandleVec<u64, (usize, usize)> {
    let peers = worker.peers();
    let mut requests: InputHandleVec<u64, (usize, usize)> = InputHandleVec::new();
    worker.dataflow::<u64, _, _>(|scope| {
        scope
            .input_from(&mut requests)
            .exchange(|_| 0)
            .unary::<timely::container::CapacityContainerBuilder<Vec<(usize, Reply)>>, _, _, _>(
                Pact,
                "Dispatch",
                move |_, _| {
                    move |input, output| {
                        input.for_each(|cap, data| {
                            let mut q = queue.lock().expect("drive queue");
                            let mut s = output.session(&cap);
                            for (w, held) in data.drain(..) {
                                // Asked to stop: what is queued stays for the next run.
                                let reply = if q.is_empty() || stop.is_set() {
                                    Reply::Done
                                } else if held == 0 || q.len() > peers {
                                    let task = q.pop_front().expect("not empty");
                                    Reply::Drive(task, q.len())
                                } else {
                                    Reply::Later
                                };
                                s.give((w, reply));
                            }
                        });
                    }
                },
            )
            .exchange(|(w, _): &(usize, Reply)| *w as u64)
            .inspect(move |(_, reply): &(usize, Reply)| {
                let mut b = inbox.borrow_mut();
                b.answered = true;
                match reply {
                    Reply::Drive(t, left) => {
                        cores.set_left(*left);
                        b.tasks.push_back(t.clone());
                    }
                    Reply::Later => b.later = true,
                    Reply::Done => {
                        cores.set_left(0);
                        b.done = true;
                    }
                }
            });
    });
    requests
}

/// Wraps every stage of the pipeline as an operator and adds the quarantine sink; returns the
/// side outputs (issues, statistics) of all of them.
fn build_stages<'s>(
    drives: timely::dataflow::StreamVec<'s, u64, DriveTask>,
    pipeline: &Pipeline,
    wctx: &WorkerCtx,
    done: impl FnMut(DriveDone) -> (Outcome, Option<String>) + 'static,
    progress: Option<Arc<crate::run::progress::RunProgress>>,
) -> timely::dataflow::StreamVec<'s, u64, Msg> {
    let scope = drives.scope();
    let (stage_gates, source_gates) = gates(pipeline);
    let mut outputs: Vec<timely::dataflow::StreamVec<'s, u64, Msg>> = Vec::new();
    for (si, decl) in pipeline.stages.iter().enumerate() {
        let out = match decl.stage.instantiate(wctx) {
            Instance::Source(src) => {
                let first = !pipeline.stages[..si].iter().any(|d| d.inputs.is_empty());
                let out = operators::source(
                    drives.clone(),
                    &decl.id,
                    src,
                    source_gates[si].clone(),
                    wctx.stop.clone(),
                    first,
                );
                match &progress {
                    Some(p) => count_rows(out, p.clone(), decl.stage.outputs()),
                    None => out,
                }
            }
            Instance::Operator(op) => {
                let inputs = decl
                    .inputs
                    .iter()
                    .map(|r| {
                        let port = r.port;
                        outputs[r.stage].clone().flat_map(move |m| m.for_port(port).then_some(m))
                    })
                    .collect();
                let modes = decl.inputs.iter().map(|r| r.mode).collect();
                operators::operator(inputs, modes, &decl.id, op, stage_gates[si].clone())
            }
        };
        outputs.push(out);
    }
    let side: Vec<_> = outputs
        .iter()
        .map(|s| {
            s.clone().flat_map(|m| {
                matches!(
                    m,
                    Msg::Start(_) | Msg::End(_) | Msg::Issue(..) | Msg::Stat(..) | Msg::Parts(..) | Msg::Ended(..)
                )
                .then_some(m)
            })
        })
        .collect();
    let mut side = scope.concatenate(side);
    if let Some(p) = progress {
        side = side.inspect(move |m| {
            if let Msg::Issue(..) = m {
                p.issue();
            }
        });
    }
    let layout = crate::sinks::parquet::Layout {
        root: pipeline.output.clone(),
        table: crate::domain::schema::TableKind::Quarantine.name().into(),
        max_rows_per_file: 1 << 20,
        row_group_rows: 1 << 16,
        row_group_bytes: 16 << 20,
        zstd_level: 3,
        kind: crate::domain::schema::TableKind::Quarantine,
        partition_by: None,
        // Its location was opened when the pipeline was loaded (`plan`): it cannot fail now.
        delta: pipeline
            .tables
            .delta_table(crate::domain::schema::TableKind::Quarantine.name())
            .map(|t| t.expect("opened at load")),
    };
    let quarantine = operators::quarantine_sink(side.clone(), pipeline.stages.len(), layout, wctx.stop.clone(), done);
    scope.concatenate([side, quarantine])
}

/// Counts a source's rows into the run's progress, by the table kind of each output port.
fn count_rows<'s>(
    out: timely::dataflow::StreamVec<'s, u64, Msg>,
    progress: Arc<crate::run::progress::RunProgress>,
    ports: &[crate::stage::Port],
) -> timely::dataflow::StreamVec<'s, u64, Msg> {
    let kinds: Vec<_> = ports.iter().map(|p| crate::run::progress::Rows::of_table(p.table)).collect();
    out.inspect(move |m| {
        if let Msg::Batch { seq, port, batch } = m {
            progress.rows(kinds.get(*port).copied().unwrap_or(crate::run::progress::Rows::Other), *seq, batch);
        }
    })
}

/// The gate of each stage that buffers some inputs and streams others, and for each source the
/// gates it waits on: those of stages it feeds only through streamed inputs.
fn gates(pipeline: &Pipeline) -> (Vec<Option<Gate>>, Vec<Vec<Gate>>) {
    let n = pipeline.stages.len();
    let mut sources: Vec<HashSet<usize>> = Vec::with_capacity(n);
    for (i, d) in pipeline.stages.iter().enumerate() {
        let mut s: HashSet<usize> = d.inputs.iter().flat_map(|r| sources[r.stage].iter().copied()).collect();
        if d.inputs.is_empty() {
            s.insert(i);
        }
        sources.push(s);
    }
    let mut stage_gates = vec![None; n];
    let mut source_gates = vec![Vec::new(); n];
    for (i, d) in pipeline.stages.iter().enumerate() {
        let of = |mode: InputMode| -> HashSet<usize> {
            d.inputs.iter().filter(|r| r.mode == mode).flat_map(|r| sources[r.stage].iter().copied()).collect()
        };
        let (buffered, streamed) = (of(InputMode::Buffered), of(InputMode::Streamed));
        if buffered.is_empty() || streamed.is_empty() {
            continue;
        }
        let gate = Gate::default();
        for s in streamed.difference(&buffered) {
            source_gates[*s].push(gate.clone());
        }
        stage_gates[i] = Some(gate);
    }
    (stage_gates, source_gates)
}

/// Gathers issues and statistics on worker 0 (statistics as a differential collection, totals
/// per key maintained as drives complete); returns the probe that says the run is done.
fn collect<'s>(
    all: timely::dataflow::StreamVec<'s, u64, Msg>,
    issues: Arc<Mutex<Vec<Issue>>>,
    stats: Arc<Mutex<BTreeMap<(StatKey, i64), i64>>>,
    ended: Arc<Mutex<Vec<(String, Outcome)>>>,
    out: PathBuf,
) -> timely::dataflow::operators::probe::Handle<u64> {
    all.clone()
        .flat_map(|m| match m {
            Msg::Ended(drive, outcome, entry) => Some((drive, outcome, entry)),
            _ => None,
        })
        .exchange(|_| 0)
        .inspect(move |(drive, outcome, entry)| {
            let mut outcome = *outcome;
            // An entry another process made (a cluster's manifest is process 0's).
            if let Some(json) = entry {
                let written = serde_json::from_str::<manifest::Entry>(json)
                    .map_err(|e| e.to_string())
                    .and_then(|e| manifest::write(&out, &e).map_err(|e| e.to_string()));
                if let Err(e) = written {
                    tracing::error!(drive = %drive, "cannot record the drive in the manifest: {e}; a rerun redoes it");
                    outcome = Outcome::Failed;
                }
            }
            ended.lock().expect("ended").push((drive.clone(), outcome));
        });
    all.clone()
        .flat_map(|m| match m {
            Msg::Issue(_, i) => Some((*i).clone()),
            _ => None,
        })
        .exchange(|_| 0)
        .inspect(move |i| issues.lock().expect("issues").push(i.clone()));
    let counted = all
        .flat_map(|m| match m {
            Msg::Stat(k, n) if n != 0 => Some((k, n)),
            _ => None,
        })
        .unary(Pact, "StatDiffs", |_, _| {
            move |input, output| {
                input.for_each(|cap, data| {
                    let t = *cap.least().expect("one time");
                    output.session(&cap).give_iterator(data.drain(..).map(|(k, n)| (k, t, n as isize)));
                });
            }
        })
        .as_collection()
        .count_total();
    counted
        .inner
        .exchange(|_| 0)
        .inspect(move |((k, total), _t, diff)| {
            *stats.lock().expect("stats").entry((k.clone(), *total as i64)).or_default() += *diff as i64;
        })
        .probe()
        .0
}
