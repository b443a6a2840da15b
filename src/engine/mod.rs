//! The engine: the only timely / differential code. A validated pipeline becomes one timely
//! dataflow per worker; drives are routed to workers by a stable hash of their id; each drive is
//! one timestamp, and when the frontier passes it the sinks commit that drive's files.
//! Run statistics are kept as a differential collection that updates as drives complete.

pub mod operators;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use arrow::record_batch::RecordBatch;
use differential_dataflow::AsCollection;
use differential_dataflow::operators::CountTotal;
use timely::dataflow::InputHandleVec;
use timely::dataflow::operators::generic::Operator;
use timely::dataflow::operators::vec::Input;
use timely::dataflow::operators::vec::Map;
use timely::dataflow::operators::{Concatenate, Exchange, Inspect, Probe};

use crate::config::Pipeline;
use crate::drive::{self, DriveTask};
use crate::stages::StageSpec;

/// Something that went wrong with part of a drive; becomes a quarantine row.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Issue {
    /// The drive.
    pub drive: String,
    /// The file, if the problem is in one file.
    pub file: Option<String>,
    /// The stage id.
    pub stage: String,
    /// Reason code (`not_a_can_log`, `malformed_lines`, ...).
    pub reason: String,
    /// Human-readable message.
    pub message: String,
    /// Skipped lines, for `malformed_lines`.
    pub bad_lines: Option<u64>,
}

/// What flows between operators inside a worker.
#[derive(Clone)]
pub enum Item {
    /// A batch from a stage's output port.
    Batch {
        /// The drive it belongs to.
        drive: Arc<str>,
        /// Output port of the producing stage.
        port: usize,
        /// The rows.
        batch: RecordBatch,
    },
    /// A problem to quarantine.
    Issue(Arc<Issue>),
    /// A statistic to add to the run summary: (key, amount).
    Stat(String, i64),
}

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
}

impl Default for RunOptions {
    fn default() -> Self {
        Self { workers: 1, processes: 1, process: 0, hosts: Vec::new() }
    }
}

/// The end-of-run report (complete on process 0).
#[derive(Debug, Clone, Default)]
pub struct Summary {
    /// Drives found.
    pub drives: u64,
    /// Aggregated statistics by key (`rows/<table>`, `files/<table>`, `bad_lines`, `frames`, ...).
    pub stats: BTreeMap<String, i64>,
    /// Every quarantined problem, sorted by drive.
    pub issues: Vec<Issue>,
    /// Wall time of the run.
    pub wall: Duration,
    /// Warnings from discovery.
    pub warnings: Vec<String>,
}

impl Summary {
    /// Rows written over all tables.
    pub fn rows_written(&self) -> i64 {
        self.stats.iter().filter(|(k, _)| k.starts_with("rows/")).map(|(_, v)| *v).sum()
    }
}

impl Summary {
    /// The summary as JSON (written to `OUT/_dashflow_summary.json`).
    pub fn to_json(&self) -> serde_json::Value {
        let rows: BTreeMap<&str, i64> =
            self.stats.iter().filter_map(|(k, v)| Some((k.strip_prefix("rows/")?, *v))).collect();
        let files: BTreeMap<&str, i64> =
            self.stats.iter().filter_map(|(k, v)| Some((k.strip_prefix("files/")?, *v))).collect();
        serde_json::json!({
            "drives": self.drives,
            "rows": rows,
            "files": files,
            "frames": self.stats.get("frames").copied().unwrap_or(0),
            "video_frames": self.stats.get("video_frames").copied().unwrap_or(0),
            "bad_lines": self.stats.get("bad_lines").copied().unwrap_or(0),
            "issues": self.issues,
            "wall_s": self.wall.as_secs_f64(),
            "rows_per_s": if self.wall.as_secs_f64() > 0.0 { self.rows_written() as f64 / self.wall.as_secs_f64() } else { 0.0 },
        })
    }
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let secs = self.wall.as_secs_f64();
        writeln!(f, "drives:      {}", self.drives)?;
        for (k, v) in &self.stats {
            if let Some(t) = k.strip_prefix("rows/") {
                let files = self.stats.get(&format!("files/{t}")).copied().unwrap_or(0);
                writeln!(f, "rows:        {t}: {v} ({files} files)")?;
            }
        }
        let stat = |k: &str| self.stats.get(k).copied().unwrap_or(0);
        if stat("files/can_logs") > 0 {
            writeln!(f, "CAN frames:  {} from {} logs", stat("frames"), stat("files/can_logs"))?;
            writeln!(f, "bad lines:   {}", stat("bad_lines"))?;
        }
        if stat("files/videos") > 0 {
            writeln!(f, "video:       {} frames out from {} files", stat("video_frames"), stat("files/videos"))?;
        }
        writeln!(f, "quarantined: {}", self.issues.len())?;
        for i in self.issues.iter().take(20) {
            let file = i.file.as_deref().map(|p| format!(" {p}")).unwrap_or_default();
            writeln!(f, "  drive {}{file}: [{}] {}: {}", i.drive, i.stage, i.reason, i.message)?;
        }
        if self.issues.len() > 20 {
            writeln!(f, "  ... {} more in the quarantine table", self.issues.len() - 20)?;
        }
        for w in &self.warnings {
            writeln!(f, "warning: {w}")?;
        }
        let rate = if secs > 0.0 { self.rows_written() as f64 / secs } else { 0.0 };
        write!(f, "wall time:   {secs:.3} s ({rate:.0} rows/s written)")
    }
}

/// Errors that stop a run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EngineError {
    /// The drives folder could not be listed.
    #[error("cannot list drives in {path}: {source}")]
    Discover {
        /// The folder.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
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
}

/// Runs a pipeline to completion. Every process of a cluster calls this with the same
/// pipeline; process 0 discovers the drives and returns the summary.
pub fn run(pipeline: Arc<Pipeline>, opts: &RunOptions) -> Result<Summary, EngineError> {
    let start = Instant::now();
    let (tasks, warnings) = if opts.process == 0 {
        drive::discover_spec(&pipeline.drives)
            .map_err(|source| EngineError::Discover { path: pipeline.drives.path.clone(), source })?
    } else {
        (Vec::new(), Vec::new())
    };
    std::fs::create_dir_all(&pipeline.output)
        .map_err(|source| EngineError::Output { path: pipeline.output.clone(), source })?;
    let n_drives = tasks.len() as u64;
    let pipeline_output = pipeline.output.clone();
    let tasks = Arc::new(Mutex::new(Some(tasks)));
    let stats: Arc<Mutex<BTreeMap<(String, i64), i64>>> = Arc::default();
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
    let (stats_w, issues_w) = (stats.clone(), issues.clone());
    let guards = timely::execute(config, move |worker| {
        let mut input: InputHandleVec<u64, DriveTask> = InputHandleVec::new();
        let pipeline = pipeline.clone();
        let (stats_w, issues_w) = (stats_w.clone(), issues_w.clone());
        let is_leader = worker.index() == 0;
        let probe = worker.dataflow::<u64, _, _>(|scope| {
            let drives = scope.input_from(&mut input).exchange(|t: &DriveTask| stable_hash(&t.id));
            let mut outputs: Vec<timely::dataflow::StreamVec<'_, u64, Item>> = Vec::new();
            let mut side: Vec<timely::dataflow::StreamVec<'_, u64, Item>> = Vec::new();
            for decl in &pipeline.stages {
                // A sink also sees its upstream stage's issues about files, to flag the rows of
                // files that ended in a fault.
                let sink = matches!(decl.spec, StageSpec::ParquetSink(_));
                let upstream = decl.input.as_ref().map(|r| {
                    let port = r.port;
                    outputs[r.stage].clone().flat_map(move |it| match &it {
                        Item::Batch { port: p, .. } if *p == port => Some(it),
                        Item::Issue(i) if sink && i.file.is_some() => Some(it),
                        _ => None,
                    })
                });
                let out = match &decl.spec {
                    StageSpec::CanRead(spec) => operators::source(
                        drives.clone(),
                        &decl.id,
                        "can_log",
                        spec.globs(&pipeline.drives.can),
                        spec.opener(),
                        None,
                    ),
                    StageSpec::VideoDecode(spec) => operators::source(
                        drives.clone(),
                        &decl.id,
                        "video",
                        spec.globs(&pipeline.drives.video),
                        spec.opener(&pipeline.drives.metadata),
                        Some(crate::stages::video_decode::start_order(&pipeline.drives.metadata)),
                    ),
                    StageSpec::CanDecode(spec) => {
                        operators::can_decode(upstream.expect("validated input"), &decl.id, (**spec).clone())
                    }
                    StageSpec::ParquetSink(spec) => operators::parquet_sink(
                        upstream.expect("validated input"),
                        &decl.id,
                        crate::sinks::parquet::Layout {
                            root: pipeline.output.clone(),
                            table: spec.table.clone(),
                            max_rows_per_file: spec.max_rows_per_file,
                            row_group_rows: spec.row_group_rows,
                            zstd_level: spec.zstd_level,
                        },
                    ),
                    #[allow(unreachable_patterns)]
                    _ => unreachable!("every stage kind has an operator"),
                };
                side.push(out.clone().flat_map(|it| match it {
                    Item::Batch { .. } => None,
                    other => Some(other),
                }));
                outputs.push(out);
            }
            let side = scope.concatenate(side);
            // Quarantine rows are a table like any other, committed per drive.
            let quarantine = operators::quarantine_sink(
                side.clone(),
                crate::sinks::parquet::Layout {
                    root: pipeline.output.clone(),
                    table: "quarantine".into(),
                    max_rows_per_file: 1 << 20,
                    row_group_rows: 1 << 16,
                    zstd_level: 3,
                },
            );
            let all = scope.concatenate([side, quarantine]);
            all.clone()
                .flat_map(|it| match it {
                    Item::Issue(i) => Some((*i).clone()),
                    _ => None,
                })
                .exchange(|_| 0)
                .inspect(move |i| issues_w.lock().expect("issues").push(i.clone()));
            // Statistics as a differential collection: totals per key, maintained as drives
            // complete, gathered on worker 0.
            let counted = all
                .flat_map(|it| match it {
                    Item::Stat(k, n) if n != 0 => Some((k, n)),
                    _ => None,
                })
                .unary(timely::dataflow::channels::pact::Pipeline, "StatDiffs", |_, _| {
                    move |input, output| {
                        input.for_each(|cap, data| {
                            let t = *cap.least().expect("one time");
                            output.session(&cap).give_iterator(data.drain(..).map(|(k, n)| (k, t, n as isize)));
                        });
                    }
                })
                .as_collection()
                .count_total();
            let probe = counted
                .inner
                .exchange(|_| 0)
                .inspect(move |((k, total), _t, diff)| {
                    *stats_w.lock().expect("stats").entry((k.clone(), *total as i64)).or_default() += *diff as i64;
                })
                .probe();
            probe.0
        });
        if is_leader {
            let tasks = tasks.lock().expect("tasks").take().unwrap_or_default();
            for t in tasks {
                let seq = t.seq;
                input.send(t);
                input.advance_to(seq + 1);
                worker.step();
            }
        }
        input.close();
        while !probe.done() {
            worker.step_or_park(Some(Duration::from_millis(50)));
        }
    })
    .map_err(EngineError::Start)?;
    for r in guards.join() {
        r.map_err(EngineError::Worker)?;
    }
    let mut summary = Summary { drives: n_drives, wall: Duration::ZERO, warnings, ..Default::default() };
    for ((k, total), net) in stats.lock().expect("stats").iter() {
        if *net > 0 {
            summary.stats.insert(k.clone(), *total);
        }
    }
    let mut issues = std::mem::take(&mut *issues.lock().expect("issues"));
    issues.sort_by(|a, b| (&a.drive, &a.file, &a.stage).cmp(&(&b.drive, &b.file, &b.stage)));
    summary.issues = issues;
    summary.wall = start.elapsed();
    if opts.process == 0 {
        let path = pipeline_output.join("_dashflow_summary.json");
        let json = serde_json::to_string_pretty(&summary.to_json()).expect("json");
        std::fs::write(&path, json + "\n").map_err(|source| EngineError::Output { path, source })?;
    }
    Ok(summary)
}

/// FNV-1a: stable across processes and runs, unlike `DefaultHasher`'s keys.
pub fn stable_hash(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}
