//! `dashflow plan PIPELINE.yaml`: a dry run before any work starts. The pipeline is validated,
//! its drives listed and inspected ([`crate::cli::inspect`]: seconds of video, of CAN, of both), the
//! frames and clips it will make counted from those seconds and the stages' settings, and one
//! drive (the smallest) run for real into a temporary folder: its wall time and output size,
//! scaled by seconds of drive, give the estimates for the fleet, and the problems met on it are
//! listed.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;

use crate::cli::inspect;
use crate::domain::schema::TableKind;
use crate::engine::{self, RunOptions};
use crate::stage::{DriveOutline, Yield};

/// One drive as the plan sees it.
#[derive(Debug, Clone, Serialize)]
pub struct DrivePlan {
    /// Drive id.
    pub drive: String,
    /// Its folder.
    pub dir: PathBuf,
    /// Input bytes.
    pub bytes: u64,
    /// Seconds of video, of CAN, of both (on the CAN clock).
    pub video_s: f64,
    /// Seconds of CAN.
    pub can_s: f64,
    /// Seconds where both exist (unknown without video or CAN).
    pub both_s: Option<f64>,
    /// Frames the video stage will make (with one).
    pub frames: Option<u64>,
    /// Clips the clip stage can make at most (with one): full windows inside the spans where
    /// both exist (a CAN gap inside a span can still cut one).
    pub clips: Option<u64>,
    /// Faults seen by inspection (cut files, unreadable logs, gaps between video files, then
    /// malformed CAN lines).
    pub faults: Vec<String>,
    /// Of those, the ones that change what the drive yields (all but malformed lines).
    #[serde(skip)]
    severe: usize,
}

/// The sample run.
#[derive(Debug, Clone, Serialize)]
pub struct Sample {
    /// The drive run.
    pub drive: String,
    /// Its seconds of drive (the longer of video and CAN).
    pub seconds: f64,
    /// Wall time of the run, seconds.
    pub wall_s: f64,
    /// Bytes written.
    pub output_bytes: u64,
    /// Rows written per table.
    pub rows: std::collections::BTreeMap<String, i64>,
    /// Problems met: `reason: file: message`.
    pub problems: Vec<String>,
}

/// What `dashflow plan` prints.
#[derive(Debug, Clone, Serialize)]
pub struct Forecast {
    /// The pipeline file.
    pub pipeline: PathBuf,
    /// Its stages, `id (type)`.
    pub stages: Vec<String>,
    /// Where it writes.
    pub output: PathBuf,
    /// The drives.
    pub drives: Vec<DrivePlan>,
    /// Problems found listing the drives.
    pub warnings: Vec<String>,
    /// The sample run (none when asked not to, or without drives).
    pub sample: Option<Sample>,
    /// Workers the estimate assumes.
    pub workers: usize,
    /// Estimated wall time of the whole run, seconds.
    pub estimated_wall_s: Option<f64>,
    /// Estimated output, bytes.
    pub estimated_output_bytes: Option<u64>,
}

/// Plans the run of `file` on `workers` workers; with `sample`, runs its smallest drive.
pub fn forecast(file: &Path, workers: usize, sample: bool) -> Result<Forecast, String> {
    let p = crate::plan::load(file).map_err(|d| d.to_string())?;
    let (tasks, mut warnings) = crate::run::drive::discover_spec(&p.drives).map_err(|e| e.to_string())?;
    if crate::run::store::is_url(&p.drives.path) {
        warnings.push("drives in object storage are listed, not inspected: their seconds, frames and clips are unknown until a run".into());
    }
    let globs: Vec<String> = p.drives.video.iter().chain(&p.drives.can).cloned().collect();
    let set = crate::run::drive::globset(&globs).map_err(|e| e.to_string())?;
    let opts = inspect::Options { metadata_file: p.drives.metadata.clone(), ..Default::default() };
    let mut drives = Vec::new();
    for t in &tasks {
        let files = if t.files.is_empty() {
            crate::run::drive::files(&t.dir, &set).unwrap_or_default()
        } else {
            t.files.clone()
        };
        let r = inspect::drive(&t.dir, files, &opts);
        let mut faults: Vec<String> =
            r.videos.iter().flat_map(|v| v.faults.iter().map(move |f| format!("{}: {f}", v.path.display()))).collect();
        faults.extend(r.can_logs.iter().filter_map(|c| c.error.as_ref().map(|e| format!("{}: {e}", c.path.display()))));
        faults.extend(r.video_gaps.iter().map(|g| format!("no video for {:.1} s between two files", g.seconds)));
        // Malformed lines are common and cost nothing: listed, but no reason not to sample.
        let minor: Vec<String> = r
            .can_logs
            .iter()
            .filter(|c| c.bad_lines > 0)
            .map(|c| format!("{}: {} malformed lines", c.path.display(), c.bad_lines))
            .collect();
        // What the stages say they will make of the drive: the first that makes frames, the
        // first that makes clips.
        let outline = DriveOutline { video_s: r.video_s, can_s: r.can_s, both: &r.both };
        let yields: Vec<Yield> = p.stages.iter().flat_map(|s| s.stage.forecast(&outline)).collect();
        drives.push(DrivePlan {
            drive: t.id.clone(),
            dir: t.dir.clone(),
            bytes: t.bytes,
            video_s: r.video_s,
            can_s: r.can_s,
            both_s: r.overlap_s,
            frames: yields.iter().find_map(|y| if let Yield::Frames(n) = y { Some(*n) } else { None }),
            clips: yields.iter().find_map(|y| if let Yield::Clips(n) = y { Some(*n) } else { None }),
            severe: faults.len(),
            faults: faults.into_iter().chain(minor).collect(),
        });
    }
    let mut f = Forecast {
        pipeline: file.to_path_buf(),
        stages: p.stages.iter().map(|s| format!("{} ({})", s.id, s.kind.name)).collect(),
        output: p.output.clone(),
        drives,
        warnings,
        sample: None,
        workers,
        estimated_wall_s: None,
        estimated_output_bytes: None,
    };
    let seconds = |d: &DrivePlan| d.video_s.max(d.can_s);
    // The smallest drive without faults (else the smallest): quick, and like the others.
    let pick = f.drives.iter().filter(|d| seconds(d) > 0.0).min_by_key(|d| (d.severe > 0, d.bytes)).cloned();
    if let (true, Some(d)) = (sample, pick) {
        let s = run_sample(file, &d, seconds(&d))?;
        let total: f64 = f.drives.iter().map(seconds).sum();
        let scale = total / s.seconds;
        let parallel = workers.clamp(1, f.drives.len().max(1)) as f64;
        f.estimated_wall_s = Some(s.wall_s * scale / parallel);
        f.estimated_output_bytes = Some((s.output_bytes as f64 * scale) as u64);
        f.sample = Some(s);
    }
    Ok(f)
}

/// Runs the pipeline over drive `d` alone into a temporary folder.
fn run_sample(file: &Path, d: &DrivePlan, seconds: f64) -> Result<Sample, String> {
    let tmp = std::env::temp_dir().join(format!("dashflow-plan-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let name = d.dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let glob = globset::escape(&name);
    let overrides = crate::plan::Overrides { output: Some(tmp.clone()), include: Some(vec![glob]) };
    let p = crate::plan::load_with(file, &overrides).map_err(|e| e.to_string())?;
    let started = Instant::now();
    let summary = engine::run(Arc::new(p), &RunOptions { workers: 1, ..Default::default() });
    let wall_s = started.elapsed().as_secs_f64();
    let bytes = du(&tmp);
    let _ = std::fs::remove_dir_all(&tmp);
    let summary = summary.map_err(|e| format!("the sample run over {} failed: {e}", d.drive))?;
    let rows = summary
        .tables
        .iter()
        .map(|(t, (rows, _))| (t.clone(), *rows))
        .filter(|(t, _)| t != TableKind::Quarantine.name())
        .collect();
    let problems = summary
        .issues
        .iter()
        .map(|i| format!("{}: {}: {}", i.reason.as_str(), i.file.as_deref().unwrap_or(&i.drive), i.message))
        .collect();
    Ok(Sample { drive: d.drive.clone(), seconds, wall_s, output_bytes: bytes, rows, problems })
}

/// Bytes of the files under `dir`.
fn du(dir: &Path) -> u64 {
    let Ok(rd) = std::fs::read_dir(dir) else { return 0 };
    rd.filter_map(|e| e.ok())
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => du(&e.path()),
            Ok(_) => e.metadata().map(|m| m.len()).unwrap_or(0),
            Err(_) => 0,
        })
        .sum()
}

/// `12.3 MiB`.
pub fn bytes(n: u64) -> String {
    let n = n as f64;
    match n {
        _ if n >= 1024.0 * 1024.0 * 1024.0 => format!("{:.2} GiB", n / 1024f64.powi(3)),
        _ if n >= 1024.0 * 1024.0 => format!("{:.1} MiB", n / 1024f64.powi(2)),
        _ => format!("{:.1} KiB", n / 1024.0),
    }
}

impl std::fmt::Display for Forecast {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "pipeline {}: {} stages: {}",
            self.pipeline.display(),
            self.stages.len(),
            self.stages.join(" -> ")
        )?;
        writeln!(f, "output:   {}", self.output.display())?;
        let opt = |x: Option<u64>| x.map_or("-".to_string(), |v| v.to_string());
        writeln!(
            f,
            "{:<28} {:>10} {:>9} {:>9} {:>9} {:>8} {:>6}",
            "drive", "input", "video_s", "can_s", "both_s", "frames", "clips"
        )?;
        for d in &self.drives {
            writeln!(
                f,
                "{:<28} {:>10} {:>9.1} {:>9.1} {:>9} {:>8} {:>6}",
                d.drive,
                bytes(d.bytes),
                d.video_s,
                d.can_s,
                d.both_s.map_or("-".into(), |b| format!("{b:.1}")),
                opt(d.frames),
                opt(d.clips)
            )?;
            for fault in &d.faults {
                writeln!(f, "    fault: {fault}")?;
            }
        }
        let sum = |g: fn(&DrivePlan) -> Option<u64>| {
            let v: Vec<u64> = self.drives.iter().filter_map(g).collect();
            (!v.is_empty()).then(|| v.iter().sum::<u64>())
        };
        let hours = self.drives.iter().map(|d| d.video_s.max(d.can_s)).sum::<f64>() / 3600.0;
        writeln!(
            f,
            "{} drives, {hours:.2} h of drive: {} video frames, at most {} clips",
            self.drives.len(),
            opt(sum(|d| d.frames)),
            opt(sum(|d| d.clips))
        )?;
        for w in &self.warnings {
            writeln!(f, "warning: {w}")?;
        }
        if let Some(s) = &self.sample {
            writeln!(
                f,
                "sample: {} ({:.1} s of drive) ran in {:.1} s on 1 worker and wrote {}",
                s.drive,
                s.seconds,
                s.wall_s,
                bytes(s.output_bytes)
            )?;
            for (t, n) in &s.rows {
                writeln!(f, "  {t}: {n} rows")?;
            }
            if s.problems.is_empty() {
                writeln!(f, "  no problems")?;
            }
            for p in &s.problems {
                writeln!(f, "  problem: {p}")?;
            }
        }
        if let (Some(w), Some(b)) = (self.estimated_wall_s, self.estimated_output_bytes) {
            writeln!(
                f,
                "estimate: {} of output, {} on {} workers (the sample's time and size per second of drive)",
                bytes(b),
                crate::run::progress::clock(std::time::Duration::from_secs_f64(w)),
                self.workers
            )?;
        }
        Ok(())
    }
}
