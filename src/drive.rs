//! Drives: one subfolder per drive under the pipeline's `drives.path`. A drive's files are found
//! by glob; an optional metadata file (`drive.json`) may give the drive another id.

use std::path::{Path, PathBuf};

use globset::{Glob, GlobSet, GlobSetBuilder};
use serde::{Deserialize, Serialize};

use crate::config::{DriveLayout, DrivesSpec};

/// A drive to process, as sent to the worker that owns it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct DriveTask {
    /// Position in the sorted drive list (the dataflow timestamp of the drive).
    pub seq: u64,
    /// Drive id (folder name, or `id` from the metadata file).
    pub id: String,
    /// The drive folder (or, in the `files` layout, the drive's one CAN log).
    pub dir: PathBuf,
}

/// Optional per-drive metadata.
#[derive(Debug, Clone, Default, Deserialize)]
pub struct DriveMeta {
    /// Overrides the folder name as the drive id.
    #[serde(default)]
    pub id: Option<String>,
}

/// Builds a glob matcher.
pub fn globset(globs: &[String]) -> Result<GlobSet, globset::Error> {
    let mut b = GlobSetBuilder::new();
    for g in globs {
        b.add(Glob::new(g)?);
    }
    b.build()
}

/// Lists the drives of a pipeline in name order, with warnings about what was skipped.
pub fn discover_spec(spec: &DrivesSpec) -> std::io::Result<(Vec<DriveTask>, Vec<String>)> {
    match spec.layout {
        DriveLayout::Folders => discover(&spec.path, &spec.include, &spec.metadata),
        DriveLayout::Files => {
            let include = globset(&spec.include).map_err(std::io::Error::other)?;
            let all: Vec<String> = spec.can.iter().chain(&spec.video).cloned().collect();
            let globs = globset(&all).map_err(std::io::Error::other)?;
            let tasks = files(&spec.path, &globs)?
                .into_iter()
                .filter(|p| include.is_empty() || p.file_name().is_some_and(|n| include.is_match(n)))
                .enumerate()
                .map(|(i, p)| DriveTask {
                    seq: i as u64,
                    id: p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
                    dir: p,
                })
                .collect();
            Ok((tasks, Vec::new()))
        }
    }
}

/// Lists the drive folders under `root` in name order.
pub fn discover(root: &Path, include: &[String], metadata: &str) -> std::io::Result<(Vec<DriveTask>, Vec<String>)> {
    let include = globset(include).map_err(std::io::Error::other)?;
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(root)?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .filter(|p| !p.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.')))
        .collect();
    dirs.sort();
    let mut warnings = Vec::new();
    let mut tasks = Vec::new();
    for dir in dirs {
        let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        if !include.is_empty() && !include.is_match(&name) {
            continue;
        }
        let meta_path = dir.join(metadata);
        let meta = match std::fs::read_to_string(&meta_path) {
            Ok(text) => match serde_json::from_str::<DriveMeta>(&text) {
                Ok(m) => m,
                Err(e) => {
                    warnings.push(format!("{}: bad drive metadata ({e}); using the folder name", meta_path.display()));
                    DriveMeta::default()
                }
            },
            Err(_) => DriveMeta::default(),
        };
        let id = meta.id.unwrap_or(name);
        tasks.push(DriveTask { seq: tasks.len() as u64, id, dir });
    }
    Ok((tasks, warnings))
}

/// Files of a drive folder matching `globs`, in name order; a drive that is a single file is
/// its own only file.
pub fn files(dir: &Path, globs: &GlobSet) -> std::io::Result<Vec<PathBuf>> {
    if dir.is_file() {
        let matches = dir.file_name().is_some_and(|n| globs.is_match(n));
        return Ok(if matches { vec![dir.to_path_buf()] } else { Vec::new() });
    }
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_file() && p.file_name().is_some_and(|n| globs.is_match(n)))
        .collect();
    out.sort();
    Ok(out)
}
