//! The `dashflow` command line: parse arguments, call the library, map errors to exit codes
//! (0 ok, 1 runtime failure, 2 bad pipeline or usage).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, Subcommand};

use dashflow::can::dbc::Database;
use dashflow::can::reader::{LogFormat, LogReader};
use dashflow::can::{SignalTable, decode, frame_view};
use dashflow::engine::{self, RunOptions};

/// `println!` that returns the error instead of panicking when standard output is closed
/// (`dashflow run ... | head`); `main` turns a broken pipe into a normal exit.
macro_rules! outln {
    ($($arg:tt)*) => {
        writeln!(std::io::stdout().lock(), $($arg)*)?
    };
}

/// `print!` as [`outln!`] does it.
macro_rules! out {
    ($($arg:tt)*) => {
        write!(std::io::stdout().lock(), $($arg)*)?
    };
}

// Batches are allocated and freed at a high rate; mimalloc keeps freed pages instead of returning
// them to the kernel, which with glibc costs a page fault per page of every new batch.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(name = "dashflow", version, about = "Turn recorded drives (dashcam video + CAN logs) into Parquet datasets")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
    /// No progress display, and only errors logged.
    #[arg(short, long, global = true)]
    quiet: bool,
    /// Log more: -v information (decoding, commits), -vv debugging.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    /// How log lines (and progress lines, when standard error is not a terminal) are written.
    #[arg(long, global = true, value_enum, default_value_t = LogStyle::Text)]
    log_format: LogStyle,
    /// Seconds between two progress lines when standard error is not a terminal (on a terminal,
    /// live bars are drawn instead).
    #[arg(long, global = true, default_value_t = 5.0)]
    progress_every: f64,
}

/// How a run treats the drives its output's manifest says are committed.
#[derive(clap::Args, Debug, Clone, Copy)]
struct IncrementalArgs {
    /// Redo every drive (default: skip drives committed with the same inputs and configuration).
    #[arg(long, conflicts_with = "only_failed")]
    force: bool,
    /// Redo only drives that have quarantine rows (and drives an earlier run left unfinished).
    #[arg(long)]
    only_failed: bool,
    /// Keep the output of drives whose input files are gone (default: removed).
    #[arg(long)]
    keep_missing: bool,
    /// When another run is writing the output: wait for it to end (default: exit at once with
    /// status 3).
    #[arg(long)]
    wait: bool,
}

impl IncrementalArgs {
    fn options(self) -> dashflow::run::manifest::Options {
        dashflow::run::manifest::Options {
            force: self.force,
            only_failed: self.only_failed,
            keep_missing: self.keep_missing,
        }
    }
}

/// A stop flag set by the first SIGINT or SIGTERM (drives in flight are abandoned, committed
/// ones stay); a second one exits at once with 130.
fn stop_on_signals() -> anyhow::Result<dashflow::stage::StopFlag> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let flag = Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [SIGINT, SIGTERM] {
        signal_hook::flag::register_conditional_shutdown(sig, 130, flag.clone())
            .context("installing signal handlers")?;
        signal_hook::flag::register(sig, flag.clone()).context("installing signal handlers")?;
    }
    Ok(dashflow::stage::StopFlag::from_atomic(flag))
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LogStyle {
    /// Human-readable lines.
    Text,
    /// One JSON object per line.
    Json,
}

#[derive(Subcommand)]
enum Cmd {
    /// Parse and validate a pipeline file; list every problem (exit 2 if any).
    Validate(ValidateArgs),
    /// Run a pipeline.
    Run(RunArgs),
    /// Ingest drives as they appear in the drives folder: each complete drive (its folder holds
    /// the marker file, or nothing in it changed for the quiet period) is run once, with the
    /// manifest keeping what is done; stops cleanly on Ctrl-C (SIGINT) or SIGTERM.
    Watch(WatchArgs),
    /// A dry run: list the drives with their seconds of video and CAN, the frames and clips the
    /// pipeline will make, and (from a run over its smallest drive into a temporary folder) the
    /// estimated output size and run time and the problems met, before any work starts.
    Plan(PlanArgs),
    /// Estimate every drive's camera-to-CAN clock offset (the pipeline's `align` stage with
    /// `offset: auto`) and print them, without building the dataset.
    Align(AlignArgs),
    /// Generate drives with known ground truth: dashcam video (H.264 MP4 files) and CAN logs
    /// (encoded through a DBC) of the same scripted drives, the true kinematics and events as
    /// Parquet, and synth.json with the clocks and files of each drive.
    Synth(SynthArgs),
    /// Label statistics of a dataset (count, mean, std, min, max and histograms per split and
    /// label) as Markdown; with --plot, PNG figures of the distributions (training against
    /// validation, linear and log scale) and of ground truth against predictions per clip.
    Stats(StatsArgs),
    /// What a drive, a folder of drives or one file holds: per video file its container, codec,
    /// size, frame rate, duration, start time (and where it came from) and faults; per CAN log
    /// its format, frames, time span, message ids with their rates, and gaps; per drive the
    /// overlap of video and CAN.
    Inspect(InspectArgs),
    /// Score several benchmark runs together: the metrics tables of benchmark outputs (each
    /// named by its folder, or NAME=FOLDER), in one report with a table per score in the paper's
    /// layout (a row per run, a column per model), written as _report.md and _report.json.
    BenchReport(BenchReportArgs),
    /// Print the JSON Schema of pipeline files (for editors: completion and checks of stage
    /// types and keys as one types; see docs/PIPELINES.md).
    PipelineSchema(PipelineSchemaArgs),
    /// Print the contract of a table schema (what schemas/<table>.json holds).
    Schema(SchemaArgs),
    /// Measure decoding one video to 256 x 256 RGB at 5 fps (output frames/s), for scripts/compare/compare_ffmpeg.py.
    BenchVideo(BenchVideoArgs),
    /// Measure reading + decoding of one CAN log on one core (frames/s), for scripts/compare/compare_cantools.py.
    BenchDecode(BenchDecodeArgs),
    /// Measure an image model (the encoder) over raw RGB frames: normalising (ImageNet mean and
    /// std, NCHW) and running in batches (frames/s), for scripts/compare/compare_onnxruntime.py.
    BenchInfer(BenchInferArgs),
}

/// The arguments of `dashflow validate`.
#[derive(clap::Args)]
struct ValidateArgs {
    /// The pipeline YAML.
    pipeline: PathBuf,
}

/// The arguments of `dashflow run`.
#[derive(clap::Args)]
struct RunArgs {
    /// The pipeline YAML.
    pipeline: PathBuf,
    /// Worker threads in this process (default: the number of cores).
    #[arg(short, long)]
    workers: Option<usize>,
    /// Processes in the cluster (each runs this same command with its own --process).
    #[arg(short = 'n', long, default_value_t = 1)]
    processes: usize,
    /// This process's index in the cluster, from 0.
    #[arg(short, long, default_value_t = 0)]
    process: usize,
    /// File with one `host:port` line per process, in process order (default: localhost ports from 2101).
    #[arg(long)]
    hostfile: Option<PathBuf>,
    /// Cores this process's threads share: workers, video decoders and their parallel
    /// chunks (default: the number of cores).
    #[arg(long)]
    cores: Option<usize>,
    #[command(flatten)]
    incremental: IncrementalArgs,
}

/// The arguments of `dashflow watch`.
#[derive(clap::Args)]
struct WatchArgs {
    /// The pipeline YAML.
    pipeline: PathBuf,
    /// Worker threads (default: the number of cores).
    #[arg(short, long)]
    workers: Option<usize>,
    /// Cores the run's threads share (default: the number of cores).
    #[arg(long)]
    cores: Option<usize>,
    /// A drive is complete when its folder holds a file of this name (for example `DONE`).
    #[arg(long)]
    marker: Option<String>,
    /// Without --marker: a drive is complete when none of its files changed for this many
    /// seconds.
    #[arg(long, default_value_t = 30.0)]
    quiet_s: f64,
    /// Seconds between two looks at the drives folder.
    #[arg(long, default_value_t = 2.0)]
    poll_s: f64,
    /// Keep the output of drives whose files are gone (default: removed).
    #[arg(long)]
    keep_missing: bool,
}

/// The arguments of `dashflow plan`.
#[derive(clap::Args)]
struct PlanArgs {
    /// The pipeline YAML.
    pipeline: PathBuf,
    /// Workers the estimate is for (default: the number of cores).
    #[arg(short, long)]
    workers: Option<usize>,
    /// Do not run the sample drive (no estimates).
    #[arg(long)]
    no_sample: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// The arguments of `dashflow align`.
#[derive(clap::Args)]
struct AlignArgs {
    /// The pipeline YAML.
    pipeline: PathBuf,
    /// Worker threads (default: the number of cores).
    #[arg(short, long)]
    workers: Option<usize>,
    /// Cores the threads share (default: the number of cores).
    #[arg(long)]
    cores: Option<usize>,
    /// Print JSON (one object per drive) instead of a table.
    #[arg(long)]
    json: bool,
}

/// The arguments of `dashflow synth`.
#[derive(clap::Args)]
struct SynthArgs {
    /// Output folder (one subfolder per drive).
    out: PathBuf,
    /// Number of drives.
    #[arg(long, default_value_t = 2)]
    drives: usize,
    /// Minutes per drive.
    #[arg(long, default_value_t = 1.0)]
    minutes: f64,
    /// Seed: the same seed writes the same bytes.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// DBC to encode through (default: the project's own, with the RAV4 layouts).
    #[arg(long)]
    dbc: Option<PathBuf>,
    /// Inject faults: malformed CAN lines, a power cut on the last drive (CAN log and last
    /// video file cut short), a missing video file on the first drive.
    #[arg(long)]
    faults: bool,
    /// CAN log formats: alternate (CSV for even drives, candump for odd), csv, candump, both.
    #[arg(long, value_enum, default_value_t = dashflow::synth::CanFormat::Alternate)]
    can_format: dashflow::synth::CanFormat,
    /// Write no video.
    #[arg(long)]
    no_video: bool,
    /// Video width, pixels.
    #[arg(long, default_value_t = 1280)]
    width: usize,
    /// Video height, pixels.
    #[arg(long, default_value_t = 720)]
    height: usize,
    /// Video frames per second.
    #[arg(long, default_value_t = 30)]
    fps: u32,
    /// Seconds per video file.
    #[arg(long, default_value_t = 60)]
    file_seconds: u32,
    /// Video files encoded at once (default: one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Every drive cruises straight at one speed (no turns, stops or other events); the
    /// same as `--script cruise`.
    #[arg(long)]
    cruise: bool,
    /// What the drives do: highway (one cruise speed per drive, with the scripted events),
    /// cruise, or varied (speed varied within the drive from 0 to 130 km/h, curves, and
    /// scenery drawn from the seed: data to train models on).
    #[arg(long, value_enum, default_value_t = dashflow::synth::Script::Highway)]
    script: dashflow::synth::Script,
}

/// The arguments of `dashflow stats`.
#[derive(clap::Args)]
struct StatsArgs {
    /// A run's output folder (its `frames` table, else its `truth` table), a table's folder, or a training output (its `losses.parquet`: the validation-loss figures).
    dataset: PathBuf,
    /// Write the figures and report.md into this folder.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// The table to describe, under DATASET.
    #[arg(long)]
    table: Option<String>,
    /// A predictions table (default: DATASET/predictions, where it exists).
    #[arg(long)]
    predictions: Option<PathBuf>,
    /// Clips plotted against the predictions.
    #[arg(long, default_value_t = 4)]
    clips: usize,
    /// Print the statistics as JSON instead of Markdown.
    #[arg(long)]
    json: bool,
}

/// The arguments of `dashflow inspect`.
#[derive(clap::Args)]
struct InspectArgs {
    /// A video file, a CAN log, a drive folder or a folder of drives.
    path: PathBuf,
    /// Check the CAN ids against this DBC.
    #[arg(long)]
    dbc: Option<PathBuf>,
    /// Check the CAN ids against the DBC of this pipeline's `can_decode` stage.
    #[arg(long, conflicts_with = "dbc")]
    pipeline: Option<PathBuf>,
    /// A silence between two CAN frames longer than this is a gap (seconds).
    #[arg(long, default_value_t = 1.0)]
    gap_s: f64,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// The arguments of `dashflow bench-report`.
#[derive(clap::Args)]
struct BenchReportArgs {
    /// Benchmark output folders (holding a `metrics` table) or metrics tables; NAME=FOLDER
    /// names the run.
    #[arg(required = true)]
    runs: Vec<String>,
    /// Write _report.md and _report.json into this folder (default: print the Markdown).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// The arguments of `dashflow pipeline-schema`.
#[derive(clap::Args)]
struct PipelineSchemaArgs {
    /// Print the reference of every stage kind and key as Markdown instead.
    #[arg(long)]
    markdown: bool,
}

/// The arguments of `dashflow schema`.
#[derive(clap::Args)]
struct SchemaArgs {
    /// Table: can_frames, can_signals, kinematics, quarantine, ... (see docs/TABLES.md).
    #[arg(required_unless_present = "markdown")]
    table: Option<String>,
    /// Print every table's columns as Markdown (docs/TABLES.md) instead.
    #[arg(long)]
    markdown: bool,
}

/// The arguments of `dashflow bench-video`.
#[derive(clap::Args)]
struct BenchVideoArgs {
    /// The video file.
    video: PathBuf,
    /// Decoder threads (0: the decoder's default).
    #[arg(long, default_value_t = 0)]
    threads: u32,
    /// Output frames per second.
    #[arg(long, default_value_t = 5)]
    fps: u64,
    /// Output size (square).
    #[arg(long, default_value_t = 256)]
    size: u32,
    /// Decode every picture (`skip_unshown: false`), as a baseline.
    #[arg(long)]
    all_pictures: bool,
    /// Write the output frames' raw RGB bytes, one after the other, to this file.
    #[arg(long)]
    dump: Option<PathBuf>,
}

/// The arguments of `dashflow bench-decode`.
#[derive(clap::Args)]
struct BenchDecodeArgs {
    /// DBC file.
    #[arg(long)]
    dbc: PathBuf,
    /// CAN log (strym CSV or candump).
    log: PathBuf,
    /// Passes over the file; the best is reported.
    #[arg(long, default_value_t = 5)]
    repeat: usize,
}

/// The arguments of `dashflow bench-infer`.
#[derive(clap::Args)]
struct BenchInferArgs {
    /// The ONNX model (input [N, 3, H, W] float32).
    model: PathBuf,
    /// Raw rgb24 frames of --size x --size, back to back.
    frames: PathBuf,
    /// Frame size (square).
    #[arg(long, default_value_t = 256)]
    size: usize,
    /// Frames per run.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Intra-op threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Passes over the frames; the best is reported.
    #[arg(long, default_value_t = 3)]
    repeat: usize,
    /// The model's input name.
    #[arg(long, default_value = "image")]
    input: String,
    /// The output read back.
    #[arg(long, default_value = "latent")]
    output: String,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging(cli.quiet, cli.verbose, cli.log_format);
    match real_main(cli) {
        Ok(code) => code,
        Err(e) => {
            if is_broken_pipe(&e) {
                return ExitCode::SUCCESS;
            }
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}

/// Logs to stderr through `tracing`, at the level `DASHFLOW_LOG` names (error, warn, info,
/// debug, trace), else as `--quiet` / `--verbose` say (default warn). Progress lines (target
/// `dashflow::run::progress`) pass unless `--quiet`.
fn init_logging(quiet: bool, verbose: u8, format: LogStyle) {
    use tracing::Level;
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let level =
        std::env::var("DASHFLOW_LOG").ok().and_then(|l| l.parse::<Level>().ok()).unwrap_or(match (quiet, verbose) {
            (true, _) => Level::ERROR,
            (false, 0) => Level::WARN,
            (false, 1) => Level::INFO,
            (false, _) => Level::DEBUG,
        });
    let mut targets = tracing_subscriber::filter::Targets::new().with_default(level);
    if !quiet && level < Level::INFO {
        targets = targets.with_target(dashflow::run::progress::TARGET, Level::INFO);
    }
    let fmt = tracing_subscriber::fmt()
        .with_max_level(Level::TRACE)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    match format {
        LogStyle::Text => fmt.with_target(false).finish().with(targets).init(),
        LogStyle::Json => fmt.json().flatten_event(true).finish().with(targets).init(),
    }
}

/// The progress display of a run: none with `--quiet`, bars on a terminal, lines otherwise.
fn progress_display(cli_quiet: bool, every: f64, format: LogStyle) -> dashflow::run::progress::Display {
    use dashflow::run::progress::Display;
    use std::io::IsTerminal;
    if cli_quiet {
        Display::Quiet
    } else if std::io::stderr().is_terminal() {
        Display::Bars
    } else {
        Display::Log { interval: std::time::Duration::from_secs_f64(every.max(0.1)), fields: format == LogStyle::Json }
    }
}

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.downcast_ref::<std::io::Error>().is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe))
}

fn real_main(cli: Cli) -> anyhow::Result<ExitCode> {
    let display = progress_display(cli.quiet, cli.progress_every, cli.log_format);
    match cli.cmd {
        Cmd::Validate(args) => validate(args),
        Cmd::Run(args) => run(args, display),
        Cmd::Watch(args) => watch(args),
        Cmd::Plan(args) => plan(args),
        Cmd::Align(args) => align(args),
        Cmd::Synth(args) => synth(args),
        Cmd::Stats(args) => stats(args),
        Cmd::Inspect(args) => inspect(args),
        Cmd::BenchReport(args) => bench_report(args),
        Cmd::BenchVideo(args) => bench_video(args),
        Cmd::BenchInfer(args) => bench_infer(args),
        Cmd::BenchDecode(args) => bench_decode(args),
        Cmd::PipelineSchema(args) => pipeline_schema(args),
        Cmd::Schema(args) => schema(args),
    }
}

/// The pipeline at `path`, validated; or `None` with every problem printed (the caller exits
/// with [`engine::EXIT_INVALID`]).
fn load_or_report(path: &Path) -> Option<dashflow::plan::Pipeline> {
    dashflow::plan::load(path).map_err(|d| eprintln!("{d}")).ok()
}

/// `--workers`, or one per core.
fn workers_or_cores(workers: Option<usize>) -> usize {
    workers.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// A command's result on standard output: pretty JSON with `--json`, else its text.
fn print_json_or_text(json: bool, value: &impl serde::Serialize, text: &dyn std::fmt::Display) -> anyhow::Result<()> {
    if json {
        outln!("{}", serde_json::to_string_pretty(value).expect("json"));
    } else {
        out!("{text}");
    }
    Ok(())
}

/// `dashflow validate`.
fn validate(args: ValidateArgs) -> anyhow::Result<ExitCode> {
    let ValidateArgs { pipeline } = args;
    match dashflow::plan::load(&pipeline) {
        Ok(p) => {
            outln!(
                "{}: ok ({} stages: {})",
                pipeline.display(),
                p.stages.len(),
                p.stages.iter().map(|s| s.id.as_str()).collect::<Vec<_>>().join(" -> ")
            );
            for w in &p.warnings {
                outln!("warning: {w}");
            }
            Ok(ExitCode::SUCCESS)
        }
        Err(d) => {
            eprintln!("{d}");
            Ok(ExitCode::from(2))
        }
    }
}

/// `dashflow run`.
fn run(args: RunArgs, display: dashflow::run::progress::Display) -> anyhow::Result<ExitCode> {
    let RunArgs { pipeline, workers, processes, process, hostfile, cores, incremental } = args;
    let wait_for_lock = incremental.wait;
    let Some(p) = load_or_report(&pipeline) else { return Ok(ExitCode::from(engine::EXIT_INVALID)) };
    if processes == 0 || process >= processes {
        eprintln!("error: --process {process} must be below --processes {processes}");
        return Ok(ExitCode::from(engine::EXIT_INVALID));
    }
    let hosts = match (&hostfile, processes) {
        (_, 1) => Vec::new(),
        (Some(f), _) => {
            let text = std::fs::read_to_string(f).with_context(|| format!("reading host file {}", f.display()))?;
            let hosts: Vec<String> = text
                .lines()
                .map(str::trim)
                .filter(|l| !l.is_empty() && !l.starts_with('#'))
                .map(String::from)
                .collect();
            if hosts.len() != processes {
                eprintln!("error: host file {} lists {} hosts for --processes {processes}", f.display(), hosts.len());
                return Ok(ExitCode::from(engine::EXIT_INVALID));
            }
            hosts
        }
        (None, n) => (0..n).map(|i| format!("127.0.0.1:{}", 2101 + i)).collect(),
    };
    let workers = workers_or_cores(workers);
    let progress = dashflow::run::progress::RunProgress::new();
    let opts = RunOptions {
        workers,
        processes,
        process,
        hosts,
        cores,
        progress: Some(progress.clone()),
        manifest: Some(incremental.options()),
        stop: stop_on_signals()?,
        wait_for_lock,
        ..Default::default()
    };
    let shown = dashflow::run::progress::spawn(progress.clone(), display);
    let summary = engine::run(Arc::new(p), &opts);
    progress.finish();
    if let Some(h) = shown {
        let _ = h.join();
    }
    let summary = match summary {
        Err(e @ engine::EngineError::Busy(dashflow::run::commit::LockError::Busy { .. })) => {
            eprintln!("error: {e}");
            return Ok(ExitCode::from(engine::EXIT_BUSY));
        }
        s => s.context("run failed")?,
    };
    if process == 0 {
        outln!("{summary}");
    }
    Ok(ExitCode::from(summary.exit_status()))
}

/// `dashflow watch`.
fn watch(args: WatchArgs) -> anyhow::Result<ExitCode> {
    let WatchArgs { pipeline, workers, cores, marker, quiet_s, poll_s, keep_missing } = args;
    let Some(p) = load_or_report(&pipeline) else { return Ok(ExitCode::from(engine::EXIT_INVALID)) };
    let workers = workers_or_cores(workers);
    let opts = dashflow::cli::watch::WatchOptions {
        readiness: dashflow::cli::watch::Readiness {
            marker,
            quiet: std::time::Duration::from_secs_f64(quiet_s.max(0.0)),
        },
        poll: std::time::Duration::from_secs_f64(poll_s.max(0.05)),
        run: RunOptions {
            workers,
            cores,
            manifest: Some(dashflow::run::manifest::Options { keep_missing, ..Default::default() }),
            stop: stop_on_signals()?,
            // A round waits for a run another command started on the output.
            wait_for_lock: true,
            ..Default::default()
        },
    };
    eprintln!("watching {} (Ctrl-C stops)", p.drives.path.display());
    let runs = dashflow::cli::watch::watch(Arc::new(p), &opts, |s| {
        // A closed standard output does not stop the watch: its summaries are in the output folder.
        let _ = writeln!(std::io::stdout().lock(), "{s}\n");
    })?;
    eprintln!("stopped after {runs} runs");
    Ok(ExitCode::SUCCESS)
}

/// `dashflow plan`.
fn plan(args: PlanArgs) -> anyhow::Result<ExitCode> {
    let PlanArgs { pipeline, workers, no_sample, json } = args;
    if load_or_report(&pipeline).is_none() {
        return Ok(ExitCode::from(engine::EXIT_INVALID));
    }
    let workers = workers_or_cores(workers);
    let f = dashflow::cli::forecast::forecast(&pipeline, workers, !no_sample).map_err(anyhow::Error::msg)?;
    print_json_or_text(json, &f, &f)?;
    Ok(ExitCode::SUCCESS)
}

/// `dashflow align`.
fn align(args: AlignArgs) -> anyhow::Result<ExitCode> {
    let AlignArgs { pipeline, workers, cores, json } = args;
    let Some(p) = load_or_report(&pipeline) else { return Ok(ExitCode::from(engine::EXIT_INVALID)) };
    let workers = workers_or_cores(workers);
    match dashflow::cli::align::estimate(&p, &RunOptions { workers, cores, ..Default::default() })? {
        None => {
            eprintln!("error: {} has no `align` stage with `offset: auto`", pipeline.display());
            Ok(ExitCode::from(2))
        }
        Some(report) => {
            print_json_or_text(json, &report.to_json(), &report)?;
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// `dashflow synth`.
fn synth(args: SynthArgs) -> anyhow::Result<ExitCode> {
    let SynthArgs {
        out,
        drives,
        minutes,
        seed,
        dbc,
        faults,
        can_format,
        no_video,
        width,
        height,
        fps,
        file_seconds,
        threads,
        cruise,
        script,
    } = args;
    let video = (!no_video).then_some(dashflow::synth::VideoSpec { width, height, fps, file_seconds });
    let script = if cruise { dashflow::synth::Script::Cruise } else { script };
    let cfg = dashflow::synth::SynthConfig { drives, minutes, seed, dbc, faults, video, can_format, threads, script };
    let started = std::time::Instant::now();
    let dirs = dashflow::synth::generate(&out, &cfg)?;
    outln!(
        "{} drives in {} in {:.1} s (DBC: {})",
        dirs.len(),
        out.display(),
        started.elapsed().as_secs_f64(),
        out.join("dashflow_synth.dbc").display()
    );
    Ok(ExitCode::SUCCESS)
}

/// `dashflow stats`.
fn stats(args: StatsArgs) -> anyhow::Result<ExitCode> {
    let StatsArgs { dataset, plot, table, predictions, clips, json } = args;
    let s = dashflow::plots::stats(&dataset, table.as_deref(), plot.as_deref(), predictions.as_deref(), clips)
        .map_err(anyhow::Error::msg)?;
    print_json_or_text(json, &s.description, &s.markdown)?;
    for f in &s.files {
        eprintln!("wrote {}", f.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// `dashflow inspect`.
fn inspect(args: InspectArgs) -> anyhow::Result<ExitCode> {
    let InspectArgs { path, dbc, pipeline, gap_s, json } = args;
    let dbc = match (dbc, pipeline) {
        (Some(d), _) => Some(Arc::new(Database::load(&d).with_context(|| format!("loading {}", d.display()))?)),
        (None, Some(p)) => {
            let Some(pipeline) = load_or_report(&p) else { return Ok(ExitCode::from(engine::EXIT_INVALID)) };
            let db = pipeline.stages.iter().find_map(|s| s.stage.can_database().cloned());
            Some(db.with_context(|| format!("{}: no stage decodes CAN with a DBC", p.display()))?)
        }
        (None, None) => None,
    };
    let opts = dashflow::cli::inspect::Options { dbc, gap_s, ..Default::default() };
    let report = dashflow::cli::inspect::inspect(&path, &opts).map_err(anyhow::Error::msg)?;
    print_json_or_text(json, &report, &report)?;
    Ok(ExitCode::SUCCESS)
}

/// `dashflow bench-report`.
fn bench_report(args: BenchReportArgs) -> anyhow::Result<ExitCode> {
    let BenchReportArgs { runs, out } = args;
    let report = dashflow::sinks::bench::runs(&runs).map_err(anyhow::Error::msg)?;
    match out {
        Some(dir) => {
            let md = dashflow::sinks::bench::write_report(&dir, &report).map_err(anyhow::Error::msg)?;
            outln!("{} runs scored together: {}", runs.len(), md.display());
        }
        None => out!("{}", report.markdown()),
    }
    Ok(ExitCode::SUCCESS)
}

/// `dashflow bench-video`.
fn bench_video(args: BenchVideoArgs) -> anyhow::Result<ExitCode> {
    let BenchVideoArgs { video, threads, fps, size, all_pictures, dump } = args;
    let opts = dashflow::video::VideoOptions {
        fps_num: fps,
        threads,
        width: size,
        height: size,
        skip_unshown: !all_pictures,
        ..Default::default()
    };
    let mut dump = dump.map(|p| std::fs::File::create(&p).map(std::io::BufWriter::new)).transpose()?;
    let t = Instant::now();
    let mut r = dashflow::video::VideoReader::open(&video, &opts)?;
    let mut frames = 0u64;
    while let Some(f) = r.next_frame() {
        std::hint::black_box(&f.pixels);
        if let Some(d) = dump.as_mut() {
            d.write_all(&f.pixels)?;
        }
        frames += 1;
    }
    if let Some(e) = r.take_error() {
        anyhow::bail!(e);
    }
    let s = t.elapsed().as_secs_f64();
    let k = r.skipped();
    outln!(
        "frames={frames} decoded={} left_out={} decode_only={} misjudged={} seconds={s:.4} frames_per_s={:.1}",
        r.decoded,
        k.left_out,
        k.decode_only,
        k.misjudged,
        frames as f64 / s
    );
    Ok(ExitCode::SUCCESS)
}

/// `dashflow bench-infer`.
fn bench_infer(args: BenchInferArgs) -> anyhow::Result<ExitCode> {
    let BenchInferArgs { model, frames, size, batch, threads, repeat, input, output } = args;
    measure_infer(&model, &frames, size, batch.max(1), threads, repeat, &input, &output)?;
    Ok(ExitCode::SUCCESS)
}

/// `dashflow bench-decode`.
fn bench_decode(args: BenchDecodeArgs) -> anyhow::Result<ExitCode> {
    let BenchDecodeArgs { dbc, log, repeat } = args;
    let db = Database::load(&dbc)?;
    let table = SignalTable::new(&db);
    let mut best = f64::INFINITY;
    let (mut frames, mut values) = (0u64, 0usize);
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        let mut r = LogReader::open(&log, LogFormat::Auto, dashflow::stages::can_read::DEFAULT_BATCH_ROWS)?;
        let (mut f, mut v) = (0u64, 0usize);
        while let Some(b) = r.next_batch()? {
            let view = frame_view(&b);
            let decoded = decode::decode_all(&db, &view, None);
            v += table.build(&view, &decoded).num_rows();
            f += b.num_rows() as u64;
        }
        best = best.min(t.elapsed().as_secs_f64());
        (frames, values) = (f, v);
    }
    // The decode step alone, on frames already read: the part cantools' `decode` does.
    let mut r = LogReader::open(&log, LogFormat::Auto, dashflow::stages::can_read::DEFAULT_BATCH_ROWS)?;
    let mut batches = Vec::new();
    while let Some(b) = r.next_batch()? {
        batches.push(b);
    }
    let mut best_decode = f64::INFINITY;
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        for b in &batches {
            let view = frame_view(b);
            std::hint::black_box(table.build(&view, &decode::decode_all(&db, &view, None)));
        }
        best_decode = best_decode.min(t.elapsed().as_secs_f64());
    }
    outln!(
        "frames={frames} values={values} seconds={best:.6} frames_per_s={:.0} decode_seconds={best_decode:.6} decode_frames_per_s={:.0}",
        frames as f64 / best,
        frames as f64 / best_decode
    );
    Ok(ExitCode::SUCCESS)
}

/// `dashflow bench-infer`: the encoder's throughput the way the `infer` stage runs it.
#[allow(clippy::too_many_arguments)]
fn measure_infer(
    model: &Path,
    frames: &Path,
    size: usize,
    batch: usize,
    threads: usize,
    repeat: usize,
    input: &str,
    output: &str,
) -> anyhow::Result<()> {
    use dashflow::infer::prep::{Color, Normalize};
    let rt = dashflow::infer::runtime(None).map_err(anyhow::Error::msg)?;
    let mut m =
        dashflow::infer::Model::open(rt, model, threads, dashflow::infer::Provider::Cpu).map_err(anyhow::Error::msg)?;
    let raw = std::fs::read(frames)?;
    let frame = size * size * 3;
    let n = raw.len() / frame;
    anyhow::ensure!(n > 0, "{}: no whole {size} x {size} RGB frame", frames.display());
    let norm = Normalize::new(Color::Rgb, 1.0 / 255.0, [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]);
    let wanted = [output.to_string()];
    let pass = |m: &mut dashflow::infer::Model| -> anyhow::Result<(f64, f64, f64)> {
        let (t, mut run_s, mut sum) = (Instant::now(), 0.0, 0.0);
        for chunk in raw[..n * frame].chunks(batch * frame) {
            let k = chunk.len() / frame;
            let mut x = Vec::with_capacity(chunk.len());
            for f in chunk.chunks_exact(frame) {
                norm.planar(f, &mut x);
            }
            let r = Instant::now();
            let out = m.run(input, &[k, 3, size, size], x, &wanted).map_err(anyhow::Error::msg)?;
            run_s += r.elapsed().as_secs_f64();
            sum += out[0].values.iter().map(|v| *v as f64).sum::<f64>();
        }
        Ok((t.elapsed().as_secs_f64(), run_s, sum))
    };
    pass(&mut m)?; // warm-up: the first runs allocate and plan
    let mut best = (f64::INFINITY, 0.0, 0.0);
    for _ in 0..repeat.max(1) {
        let r = pass(&mut m)?;
        if r.0 < best.0 {
            best = r;
        }
    }
    outln!(
        "frames={n} batch={batch} threads={threads} seconds={:.4} frames_per_s={:.2} run_seconds={:.4} checksum={:.6e} runtime={}",
        best.0,
        n as f64 / best.0,
        best.1,
        best.2,
        rt.version
    );
    Ok(())
}

/// `dashflow pipeline-schema`.
fn pipeline_schema(args: PipelineSchemaArgs) -> anyhow::Result<ExitCode> {
    if args.markdown {
        out!("{}", dashflow::cli::pipeline_schema::markdown());
    } else {
        outln!("{}", serde_json::to_string_pretty(&dashflow::plan::json_schema()).expect("json"));
    }
    Ok(ExitCode::SUCCESS)
}

/// `dashflow schema`.
fn schema(args: SchemaArgs) -> anyhow::Result<ExitCode> {
    use dashflow::domain::schema;
    if args.markdown {
        out!("{}", schema::tables_markdown());
        return Ok(ExitCode::SUCCESS);
    }
    let kind = args.table.as_deref().and_then(schema::TableKind::named);
    match kind.and_then(|k| Some((k, k.contract()?))) {
        Some((kind, s)) => {
            std::io::stdout().write_all(schema::contract_json(kind, &s).as_bytes())?;
            Ok(ExitCode::SUCCESS)
        }
        None => {
            let tables: Vec<&str> = schema::TableKind::contracted().map(|k| k.name()).collect();
            eprintln!("error: unknown table `{}`; tables: {}", args.table.unwrap_or_default(), tables.join(", "));
            Ok(ExitCode::from(2))
        }
    }
}
