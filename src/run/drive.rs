//! Drives: one subfolder per drive under the pipeline's `drives.path` (or, in the `files`
//! layout, the files sharing a stem). A drive's files are found by glob; an optional metadata
//! file (`drive.json`) may give the drive another id.

use std::path::{Path, PathBuf};

use globset::{Glob, GlobSet, GlobSetBuilder};
use serde::{Deserialize, Serialize};

use crate::config::{DriveLayout, DrivesSpec};
use crate::run::store;
use crate::stage::{DriveCtx, Origin};
use std::sync::Arc;

/// A drive to process, as handed to the worker that takes it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct DriveTask {
    /// Position in the hand-out order (the dataflow timestamp of the drive).
    pub seq: u64,
    /// Drive id (folder name, file stem, or `id` from the metadata file).
    pub id: String,
    /// The drive folder (in the `files` layout, the folder of its files).
    pub dir: PathBuf,
    /// In the `files` layout, the drive's files (all with the drive's stem).
    pub files: Vec<PathBuf>,
    /// Bytes of its files: drives are handed out largest first.
    pub bytes: u64,
    /// A drive in object storage: its objects (`dir` and `files` are then their URLs, until the
    /// worker that takes it stages it, see [`DriveTask::staged`]).
    pub remote: Option<store::RemoteDrive>,
    /// Set by [`DriveTask::staged`] on the copy its stages read (which keeps `remote`).
    #[serde(skip)]
    pub origin: Option<Arc<Origin>>,
}

impl DriveTask {
    /// A drive on the local disk.
    pub fn local(id: impl Into<String>, dir: impl Into<PathBuf>, files: Vec<PathBuf>, bytes: u64) -> Self {
        Self { seq: 0, id: id.into(), dir: dir.into(), files, bytes, remote: None, origin: None }
    }

    /// The context stages see.
    pub fn ctx(&self) -> DriveCtx {
        DriveCtx {
            seq: self.seq,
            id: self.id.as_str().into(),
            dir: self.dir.clone(),
            files: self.files.clone(),
            origin: self.origin.clone(),
        }
    }

    /// The name of the drive's spool folder (object storage).
    fn spool_name(&self) -> String {
        format!("{}-{}", self.seq, partition_value(&self.id))
    }

    /// A drive in object storage copied into its spool folder ([`store::stage`]): the task
    /// its stages read, with its folder (and files) in the spool and its [`Origin`] (the
    /// drive's URL, to name its files in messages, and the objects that could not be read).
    /// `None` for a local drive.
    pub fn staged(&self) -> Option<DriveTask> {
        let remote = self.remote.as_ref()?;
        let s = store::stage(&self.spool_name(), remote);
        tracing::debug!(drive = %self.id, bytes = s.bytes, failed = s.failed.len(), "staged");
        let files = if self.files.is_empty() {
            Vec::new()
        } else {
            remote.objects.iter().filter(|o| !s.failed.iter().any(|f| f.0 == **o)).map(|o| s.dir.join(&o.rel)).collect()
        };
        // In the `files` layout the spool folder stands for the fleet's prefix.
        let origin = Origin {
            spool: s.dir.clone(),
            url: self.dir.display().to_string(),
            failed: s.failed.into_iter().map(|(o, why)| (o.url, why)).collect(),
        };
        Some(DriveTask { dir: s.dir, files, origin: Some(Arc::new(origin)), ..self.clone() })
    }

    /// Removes the spool folder of a drive in object storage.
    pub fn unstage(&self) {
        if self.remote.is_some() {
            store::unstage(&self.spool_name());
        }
    }
}

/// Optional per-drive metadata.
#[derive(Debug, Clone, Default, Deserialize)]
pub struct DriveMeta {
    /// Overrides the folder name as the drive id.
    #[serde(default)]
    pub id: Option<String>,
}

/// Makes a drive id a single path component, one to one: characters other than ASCII letters,
/// digits, `-`, `_` and `.` are percent-encoded (as Hive and pyarrow's `segment_encoding="uri"`
/// expect), so `a b` and `a_b` stay two folders.
pub fn partition_value(drive: &str) -> String {
    let mut out = String::with_capacity(drive.len());
    for b in drive.bytes() {
        if b.is_ascii_alphanumeric() || b"-_.".contains(&b) {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

/// Discovery failed: the folder cannot be listed, or two drives would share an id.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DiscoverError {
    /// The drives folder could not be listed.
    #[error("cannot list drives in {path}: {source}")]
    Io {
        /// The folder.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// Drives whose ids collide (their output would overwrite each other).
    #[error("{}", .0.join("; "))]
    Collisions(Vec<String>),
}

/// Builds a glob matcher.
pub fn globset(globs: &[String]) -> Result<GlobSet, globset::Error> {
    let mut b = GlobSetBuilder::new();
    for g in globs {
        b.add(Glob::new(g)?);
    }
    b.build()
}

/// Lists the drives of a pipeline, largest first (ties in name order), with warnings about
/// what was skipped. Two drives with the same id (after the partition-name mapping) are
/// refused, naming both paths.
pub fn discover_spec(spec: &DrivesSpec) -> Result<(Vec<DriveTask>, Vec<String>), DiscoverError> {
    let io = |source| DiscoverError::Io { path: spec.path.clone(), source };
    let (mut tasks, warnings) = match spec.layout {
        _ if store::is_url(&spec.path) => discover_remote(spec).map_err(io)?,
        DriveLayout::Folders => discover(&spec.path, &spec.include, &spec.metadata).map_err(io)?,
        DriveLayout::Files => (discover_files(spec).map_err(io)?, Vec::new()),
    };
    let mut seen: std::collections::HashMap<String, PathBuf> = std::collections::HashMap::new();
    let mut collisions = Vec::new();
    for t in &tasks {
        let shown = t.files.first().unwrap_or(&t.dir).clone();
        if let Some(first) = seen.insert(partition_value(&t.id), shown.clone()) {
            collisions.push(format!(
                "drives {} and {} both have the id `{}`; give one another id (`id` in its {})",
                first.display(),
                shown.display(),
                t.id,
                spec.metadata
            ));
        }
    }
    if !collisions.is_empty() {
        return Err(DiscoverError::Collisions(collisions));
    }
    tasks.sort_by(|a, b| b.bytes.cmp(&a.bytes).then_with(|| a.id.cmp(&b.id)));
    for (i, t) in tasks.iter_mut().enumerate() {
        t.seq = i as u64;
    }
    Ok((tasks, warnings))
}

/// The `files` layout: every CAN log or video directly in the folder; files with the same stem
/// (`trip.csv` and `trip.mp4`) are one drive.
fn discover_files(spec: &DrivesSpec) -> std::io::Result<Vec<DriveTask>> {
    let include = globset(&spec.include).map_err(std::io::Error::other)?;
    let all: Vec<String> = spec.can.iter().chain(&spec.video).cloned().collect();
    let globs = globset(&all).map_err(std::io::Error::other)?;
    let mut by_stem: std::collections::BTreeMap<String, Vec<PathBuf>> = std::collections::BTreeMap::new();
    for p in files(&spec.path, &globs)? {
        if !include.is_empty() && !p.file_name().is_some_and(|n| include.is_match(n)) {
            continue;
        }
        let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        by_stem.entry(stem).or_default().push(p);
    }
    Ok(by_stem
        .into_iter()
        .map(|(id, files)| {
            let bytes = files.iter().filter_map(|f| f.metadata().ok()).map(|m| m.len()).sum();
            DriveTask::local(id, spec.path.clone(), files, bytes)
        })
        .collect())
}

/// The drives of a fleet in object storage, grouped as the local layouts group files: in
/// `folders`, the objects below each first path component (hidden ones aside); in `files`, the
/// CAN logs and videos directly under the prefix, by stem.
fn discover_remote(spec: &DrivesSpec) -> std::io::Result<(Vec<DriveTask>, Vec<String>)> {
    let fleet = spec.path.display().to_string();
    let listed = store::list(&fleet).map_err(std::io::Error::other)?;
    let include = globset(&spec.include).map_err(std::io::Error::other)?;
    let hidden = |c: &str| c.starts_with('.');
    let mut groups: std::collections::BTreeMap<String, Vec<store::Object>> = Default::default();
    match spec.layout {
        DriveLayout::Folders => {
            for (mut o, parts) in listed {
                if parts.len() < 2 || parts.iter().any(|c| hidden(c)) {
                    continue;
                }
                o.rel = parts[1..].join("/");
                groups.entry(parts[0].clone()).or_default().push(o);
            }
        }
        DriveLayout::Files => {
            let all: Vec<String> = spec.can.iter().chain(&spec.video).cloned().collect();
            let globs = globset(&all).map_err(std::io::Error::other)?;
            for (o, parts) in listed {
                // As on disk: every file named by the globs, and by `include` if it has any.
                let named = |n: &str| globs.is_match(n) && (include.is_empty() || include.is_match(n));
                if parts.len() != 1 || hidden(&parts[0]) || !named(&parts[0]) {
                    continue;
                }
                let stem =
                    Path::new(&parts[0]).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
                groups.entry(stem).or_default().push(o);
            }
        }
    }
    let mut warnings = Vec::new();
    let mut tasks = Vec::new();
    let root = fleet.trim_end_matches('/');
    for (name, objects) in groups {
        let (dir, files): (String, Vec<PathBuf>) = match spec.layout {
            DriveLayout::Folders if !include.is_empty() && !include.is_match(&name) => continue,
            DriveLayout::Folders => (format!("{root}/{name}"), Vec::new()),
            DriveLayout::Files => (root.to_string(), objects.iter().map(|o| PathBuf::from(&o.url)).collect()),
        };
        let mut id = name;
        if spec.layout == DriveLayout::Folders
            && let Some(meta) = objects.iter().find(|o| o.rel == spec.metadata)
        {
            match store::read_small(&fleet, meta).map(|b| serde_json::from_slice::<DriveMeta>(&b)) {
                Ok(Ok(m)) => id = m.id.filter(|i| !i.is_empty()).unwrap_or(id),
                Ok(Err(e)) => warnings.push(format!("{}: bad drive metadata ({e}); using the folder name", meta.url)),
                Err(e) => warnings.push(format!("{e}; using the folder name")),
            }
        }
        let bytes = objects.iter().map(|o| o.bytes).sum();
        let remote = Some(store::RemoteDrive { fleet: fleet.clone(), objects });
        tasks.push(DriveTask { remote, ..DriveTask::local(id, dir, files, bytes) });
    }
    Ok((tasks, warnings))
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
    // A dashflow output inside the drives folder (its lock file says so) is no drive.
    dirs.retain(|d| {
        let output = d.join(crate::run::commit::LOCK_FILE).exists();
        if output {
            warnings.push(format!("{}: a dashflow output, not a drive: left out", d.display()));
        }
        !output
    });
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
        let id = meta.id.filter(|i| !i.is_empty()).unwrap_or(name);
        let bytes = std::fs::read_dir(&dir)
            .map(|rd| rd.filter_map(|e| e.ok()?.metadata().ok()).filter(|m| m.is_file()).map(|m| m.len()).sum())
            .unwrap_or(0);
        tasks.push(DriveTask::local(id, dir, Vec::new(), bytes));
    }
    Ok((tasks, warnings))
}

/// The files of a drive matching `globs`, in name order: in the `files` layout those of the
/// drive's own files that match, otherwise the matching files of its folder.
pub fn drive_files(drive: &DriveCtx, globs: &GlobSet) -> std::io::Result<Vec<PathBuf>> {
    if drive.files.is_empty() {
        return files(&drive.dir, globs);
    }
    Ok(drive.files.iter().filter(|p| p.file_name().is_some_and(|n| globs.is_match(n))).cloned().collect())
}

/// Files of a drive folder matching `globs`, in name order; a drive that is a single file is
/// its own only file.
pub fn files(dir: &Path, globs: &GlobSet) -> std::io::Result<Vec<PathBuf>> {
    if dir.is_file() {
        let matches = dir.file_name().is_some_and(|n| globs.is_match(n));
        return Ok(if matches { vec![dir.to_path_buf()] } else { Vec::new() });
    }
    // Everything named like a drive file, regular or not: a dangling link, a folder or a FIFO
    // with such a name is reported by the stage that reads it (`not_a_file`), never skipped
    // without a word.
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.file_name().is_some_and(|n| globs.is_match(n)))
        .collect();
    out.sort();
    Ok(out)
}

/// Why `path` cannot be read as a file (a dangling link, a folder, a FIFO, a socket, a device),
/// or `None` for a regular file (or a link to one). A FIFO is never opened: opening one blocks
/// until something writes to it.
pub fn not_a_file(path: &Path) -> Option<String> {
    use std::os::unix::fs::FileTypeExt;
    let link = std::fs::symlink_metadata(path).ok().is_some_and(|m| m.file_type().is_symlink());
    let t = match std::fs::metadata(path) {
        Ok(m) => m.file_type(),
        Err(_) if link => return Some("a symbolic link to nothing".into()),
        Err(e) => return Some(e.to_string()),
    };
    let what = if t.is_file() {
        return None;
    } else if t.is_dir() {
        "a folder"
    } else if t.is_fifo() {
        "a FIFO (named pipe)"
    } else if t.is_socket() {
        "a socket"
    } else {
        "a device"
    };
    Some(format!("{what}, not a file"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(path: &Path, layout: DriveLayout) -> DrivesSpec {
        DrivesSpec {
            path: path.into(),
            can: vec!["*.csv".into(), "*.log".into()],
            video: vec!["*.mp4".into()],
            metadata: "drive.json".into(),
            include: Vec::new(),
            layout,
        }
    }

    #[test]
    fn partition_names_are_one_to_one() {
        assert_eq!(partition_value("a_b"), "a_b");
        assert_eq!(partition_value("a b"), "a%20b");
        assert_eq!(partition_value("a/b%"), "a%2Fb%25");
        assert_ne!(partition_value("a b"), partition_value("a_b"));
    }

    // `trip.csv` + `trip.mp4` and `a.csv` + `a.log` were two drives each with one id, and
    // destroyed each other's output.
    #[test]
    fn files_with_one_stem_are_one_drive() {
        let tmp = tempfile::tempdir().unwrap();
        for f in ["trip.csv", "trip.mp4", "a.csv", "a.log", "b.csv"] {
            std::fs::write(tmp.path().join(f), f).unwrap();
        }
        let (tasks, _) = discover_spec(&spec(tmp.path(), DriveLayout::Files)).unwrap();
        let mut ids: Vec<(&str, usize)> = tasks.iter().map(|t| (t.id.as_str(), t.files.len())).collect();
        ids.sort();
        assert_eq!(ids, vec![("a", 2), ("b", 1), ("trip", 2)]);
    }

    // Two folders whose drive.json give the same id wrote into one partition.
    #[test]
    fn colliding_ids_are_refused_with_both_paths() {
        let tmp = tempfile::tempdir().unwrap();
        for d in ["x", "y", "a b", "a_b"] {
            std::fs::create_dir(tmp.path().join(d)).unwrap();
        }
        std::fs::write(tmp.path().join("x/drive.json"), r#"{"id": "same"}"#).unwrap();
        std::fs::write(tmp.path().join("y/drive.json"), r#"{"id": "same"}"#).unwrap();
        let err = discover_spec(&spec(tmp.path(), DriveLayout::Folders)).unwrap_err().to_string();
        assert!(err.contains("/x and ") && err.contains("/y both have the id `same`"), "{err}");
        // `a b` and `a_b` do not collide: their partition names differ.
        assert!(!err.contains("a_b"), "{err}");
    }

    #[test]
    fn largest_drive_first() {
        let tmp = tempfile::tempdir().unwrap();
        for (d, n) in [("a", 10), ("b", 1000), ("c", 100)] {
            std::fs::create_dir(tmp.path().join(d)).unwrap();
            std::fs::write(tmp.path().join(d).join("can.csv"), vec![b'x'; n]).unwrap();
        }
        let (tasks, _) = discover_spec(&spec(tmp.path(), DriveLayout::Folders)).unwrap();
        let order: Vec<(&str, u64)> = tasks.iter().map(|t| (t.id.as_str(), t.seq)).collect();
        assert_eq!(order, vec![("b", 0), ("c", 1), ("a", 2)]);
    }
}
