//! `dashflow watch`: ingests drives as they appear. Every `poll` the drives folder is listed;
//! a drive is complete when its folder holds the marker file (`--marker`), or else when none
//! of its files has changed for the quiet period. When a complete drive is new or changed
//! against the manifest (or a committed drive's files are gone), one incremental run does
//! exactly those ([`crate::engine::run`] with a [`DriveFilter`]); the rest is never
//! recomputed. A stop request (SIGINT) ends the loop after the run in progress abandons its
//! drives in flight.

use std::sync::Arc;
use std::time::{Duration, SystemTime};

use crate::engine::{self, DriveFilter, RunOptions, Summary};
use crate::plan::Pipeline;
use crate::run::drive::DriveTask;
use crate::run::manifest;

/// When a drive counts as complete.
#[derive(Debug, Clone)]
pub struct Readiness {
    /// A file whose presence in the drive folder says the drive is complete.
    pub marker: Option<String>,
    /// Without a marker: no file of the drive changed for this long.
    pub quiet: Duration,
}

impl Readiness {
    /// Whether the drive is complete on disk now.
    pub fn ready(&self, task: &DriveTask, now: SystemTime) -> bool {
        if let Some(m) = &self.marker
            && task.files.is_empty()
        {
            return task.dir.join(m).exists();
        }
        let Ok(files) = manifest::input_files(task) else { return false };
        !files.is_empty()
            && files.iter().all(|(_, m)| {
                m.modified().ok().and_then(|t| now.duration_since(t).ok()).is_some_and(|age| age >= self.quiet)
            })
    }
}

/// How often to look, and what else a run needs.
#[derive(Debug, Clone)]
pub struct WatchOptions {
    /// When a drive is complete.
    pub readiness: Readiness,
    /// Time between two looks at the drives folder.
    pub poll: Duration,
    /// Options of each run (workers, cores, manifest options, stop flag).
    pub run: RunOptions,
}

/// Drives that a run would do now: complete, and new, changed, or gone against the manifest.
pub fn work_waiting(pipeline: &Pipeline, opts: &WatchOptions) -> Result<usize, engine::EngineError> {
    let (found, _) = crate::run::drive::discover_spec(&pipeline.drives)?;
    let now = SystemTime::now();
    let ready: Vec<DriveTask> = found.into_iter().filter(|t| opts.readiness.ready(t, now)).collect();
    let (entries, _) = manifest::load(&pipeline.output);
    let mopts = opts.run.manifest.unwrap_or_default();
    let d = manifest::decide(&pipeline.output, ready, entries, &|id| pipeline.drive_fingerprint(id), mopts);
    let gone = if mopts.keep_missing { 0 } else { d.gone.len() };
    Ok(d.run.len() + gone)
}

/// Watches until the stop flag is set; `each` is called with every run's summary. Returns the
/// number of runs.
pub fn watch(
    pipeline: Arc<Pipeline>,
    opts: &WatchOptions,
    mut each: impl FnMut(&Summary),
) -> Result<usize, engine::EngineError> {
    if crate::run::store::is_url(&pipeline.drives.path) {
        // Readiness is judged from the files on disk (a quiet period, a marker file).
        let source = std::io::Error::other(
            "`dashflow watch` watches a local folder; run `dashflow run` for a fleet in object storage",
        );
        return Err(crate::run::drive::DiscoverError::Io { path: pipeline.drives.path.clone(), source }.into());
    }
    let mut runs = 0;
    let readiness = opts.readiness.clone();
    let filter = DriveFilter(Arc::new(move |t: &DriveTask| readiness.ready(t, SystemTime::now())));
    let run_opts = RunOptions { ready: Some(filter), ..opts.run.clone() };
    tracing::info!(drives = %pipeline.drives.path.display(), "watching for drives");
    let mut pipeline = pipeline;
    while !opts.run.stop.is_set() {
        if pipeline.depends_on_fleet() {
            // A stage decided from the drives found at validation (a split balanced over the
            // hours): validated again, so drives that arrived since are part of the decision.
            match crate::plan::load(&pipeline.file) {
                Ok(p) => pipeline = Arc::new(p),
                Err(d) => tracing::warn!(
                    "{}: validated again, it fails; the last valid one is kept:\n{d}",
                    pipeline.file.display()
                ),
            }
        }
        if work_waiting(&pipeline, opts)? > 0 {
            let summary = engine::run(pipeline.clone(), &run_opts)?;
            runs += 1;
            each(&summary);
            continue;
        }
        let until = std::time::Instant::now() + opts.poll;
        while std::time::Instant::now() < until && !opts.run.stop.is_set() {
            std::thread::sleep(Duration::from_millis(50).min(opts.poll));
        }
    }
    Ok(runs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_drive_is_ready_with_its_marker_or_after_the_quiet_period() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("d");
        std::fs::create_dir_all(&dir).unwrap();
        let task = DriveTask::local("d", dir.clone(), Vec::new(), 0);
        let marker = Readiness { marker: Some("DONE".into()), quiet: Duration::ZERO };
        let quiet = Readiness { marker: None, quiet: Duration::from_secs(10) };
        let now = SystemTime::now();
        assert!(!quiet.ready(&task, now), "an empty folder is not a drive yet");
        std::fs::write(dir.join("log.csv"), "x").unwrap();
        assert!(!marker.ready(&task, now));
        assert!(!quiet.ready(&task, now));
        assert!(quiet.ready(&task, now + Duration::from_secs(11)));
        std::fs::write(dir.join("DONE"), "").unwrap();
        assert!(marker.ready(&task, now));
    }
}
