//! The manifest of committed drives: what makes a rerun incremental. One small JSON file per
//! drive in `OUT/_manifest/` (written with a rename, after every table has committed the
//! drive), holding the drive's input files (size, modification time and BLAKE3 hash), the
//! fingerprint of the pipeline configuration that made it, the partitions committed, and its
//! quarantine count. A rerun compares each drive found against its entry and runs only what is
//! new or changed ([`decide`]); the output of a drive whose inputs are gone is removed.
//!
//! An entry is written in state `started` before a drive is handed out and in state
//! `committed` once every table holds it, so a run killed at any point leaves the drives it was
//! writing marked for another try, and the next run replaces their partitions whole.
//!
//! No timely here, and nothing of the stages: the engine calls it.

use std::collections::BTreeMap;
use std::fs;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::config::yaml::{Node, NodeKind};
use crate::config::{DriveLayout, DrivesSpec};
use crate::run::drive::{DriveTask, partition_value};

/// The manifest's folder under the output (`_` keeps dataset readers out of it).
pub const DIR: &str = "_manifest";

/// Where a drive is in its last run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum State {
    /// Handed out; not (yet) committed by every table.
    Started,
    /// Every table committed it.
    Committed,
}

/// One input file of a drive.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputFile {
    /// The file.
    pub path: PathBuf,
    /// Its size.
    pub bytes: u64,
    /// Its modification time, in ns since the Unix epoch.
    pub mtime_ns: i64,
    /// BLAKE3 of its content (hex); empty in a `started` entry.
    pub blake3: String,
}

/// A partition folder committed for the drive, relative to the output.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Partition {
    /// `frames/drive=X`, `clips/split=train/drive=X`, `_staging/lerobot/drive=X`.
    pub path: String,
    /// Its files with their sizes.
    pub files: Vec<(String, u64)>,
    /// The Delta table that holds it (`output.format: delta`), whose log names its files;
    /// `None`: a folder under the output.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delta: Option<String>,
}

/// A drive's manifest entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    /// Drive id.
    pub drive: String,
    /// Its folder.
    pub dir: PathBuf,
    /// Committed, or only started.
    pub state: State,
    /// Fingerprint of the pipeline configuration ([`fingerprint`]).
    pub config: String,
    /// The drive's input files.
    pub inputs: Vec<InputFile>,
    /// What the tables hold of it.
    pub tables: Vec<Partition>,
    /// Its quarantine rows.
    pub issues: usize,
    /// Its contribution to the dataset statistics (`stats::drive_stats`).
    #[serde(default)]
    pub stats: Vec<(crate::domain::stats::Key, crate::domain::stats::Part)>,
    /// When the entry was written, in ms since the Unix epoch.
    pub written_unix_ms: u64,
    /// The dashflow version that wrote it.
    pub dashflow: String,
}

/// How a run treats drives it has already committed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Options {
    /// Redo every drive.
    pub force: bool,
    /// Redo only drives that got quarantine rows (and drives a run left unfinished).
    pub only_failed: bool,
    /// Keep the output of drives whose inputs are gone.
    pub keep_missing: bool,
}

/// Why a drive is run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Why {
    /// Not in the manifest.
    New,
    /// An input file was added, removed or changed content.
    InputsChanged,
    /// The pipeline's configuration (a stage's settings, a DBC or model file) changed.
    ConfigChanged,
    /// Its committed partitions are not what the manifest says (a part file removed, added or
    /// changed by hand).
    OutputChanged,
    /// An earlier run handed it out and did not commit it.
    Unfinished,
    /// It has quarantine rows (`--only-failed`).
    Failed,
    /// `--force`.
    Forced,
}

impl Why {
    /// The name used in the summary.
    pub fn as_str(self) -> &'static str {
        match self {
            Why::New => "new",
            Why::InputsChanged => "inputs changed",
            Why::ConfigChanged => "configuration changed",
            Why::OutputChanged => "output changed",
            Why::Unfinished => "unfinished",
            Why::Failed => "failed before",
            Why::Forced => "forced",
        }
    }
}

/// What a run will do with the drives found.
#[derive(Debug, Default)]
pub struct Decision {
    /// Drives to run, with why, in hand-out order.
    pub run: Vec<(DriveTask, Why)>,
    /// Committed drives with nothing changed.
    pub skipped: Vec<String>,
    /// Changed or new drives that `--only-failed` leaves for a later run.
    pub pending: Vec<String>,
    /// Entries of drives whose input files are all gone.
    pub gone: Vec<Entry>,
    /// Unchanged entries whose files were only touched (new modification times, same
    /// content): rewritten so the next comparison is cheap again.
    pub touched: Vec<Entry>,
    /// Problems reading the manifest or the inputs (the drive is then run).
    pub warnings: Vec<String>,
}

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

use crate::run::commit::mtime_ns;

/// BLAKE3 of a file's content, hex.
pub fn hash_file(path: &Path) -> std::io::Result<String> {
    let mut f = fs::File::open(path)?;
    let mut h = blake3::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().to_hex().to_string())
}

/// A drive's input files: in the `files` layout its own files, otherwise every regular file of
/// its folder (hidden ones aside), in name order. Every file is counted, not only those a
/// stage reads: a drive's metadata, reference events or notes are inputs as much as its logs.
pub fn input_files(task: &DriveTask) -> std::io::Result<Vec<(PathBuf, fs::Metadata)>> {
    let paths: Vec<PathBuf> = if task.files.is_empty() {
        fs::read_dir(&task.dir)?
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| !p.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.')))
            .collect()
    } else {
        task.files.clone()
    };
    let mut out: Vec<(PathBuf, fs::Metadata)> =
        paths.into_iter().filter_map(|p| fs::metadata(&p).ok().filter(|m| m.is_file()).map(|m| (p, m))).collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// The inputs of a drive in object storage, from its listing: each object's URL, size,
/// modification time and ETag (as `etag:<etag>`, where a local file has its BLAKE3). An object
/// the run could not read (`task.origin`'s failures) has no hash, so the next run redoes the
/// drive.
fn remote_inputs(task: &DriveTask) -> Option<Vec<InputFile>> {
    let remote = task.remote.as_ref()?;
    let failed = |url: &str| task.origin.as_ref().is_some_and(|o| o.failed.iter().any(|(u, _)| u == url));
    Some(
        remote
            .objects
            .iter()
            .map(|o| InputFile {
                path: PathBuf::from(&o.url),
                bytes: o.bytes,
                mtime_ns: o.modified_ns,
                blake3: match &o.etag {
                    Some(e) if !failed(&o.url) => format!("etag:{e}"),
                    _ => String::new(),
                },
            })
            .collect(),
    )
}

/// The folder a drive's entry names: its URL for a drive in object storage.
fn drive_dir(task: &DriveTask) -> PathBuf {
    match &task.origin {
        Some(o) => PathBuf::from(&o.url),
        None => task.dir.clone(),
    }
}

/// Whether an input file (or a drive folder) recorded in the manifest is still there: for an
/// object, whether the fleet's last listing had it.
fn still_there(path: &Path) -> bool {
    if crate::run::store::is_url(path) {
        crate::run::store::was_listed(&path.display().to_string())
    } else {
        path.exists()
    }
}

/// Compares a drive's files with its entry: `Some(inputs)` (modification times refreshed)
/// when the content is the same, `None` when a file was added, removed or changed. Size and
/// modification time are the fast path; a file whose time changed but not its size is hashed.
pub fn same_inputs(entry: &Entry, task: &DriveTask) -> std::io::Result<Option<Vec<InputFile>>> {
    if let Some(now) = remote_inputs(task) {
        let same = now == entry.inputs && now.iter().all(|f| !f.blake3.is_empty());
        return Ok(same.then_some(now));
    }
    let now = input_files(task)?;
    if now.len() != entry.inputs.len() {
        return Ok(None);
    }
    let mut out = Vec::with_capacity(now.len());
    for ((path, m), old) in now.iter().zip(&entry.inputs) {
        if *path != old.path || m.len() != old.bytes || old.blake3.is_empty() {
            return Ok(None);
        }
        let t = mtime_ns(m);
        if t != old.mtime_ns && hash_file(path)? != old.blake3 {
            return Ok(None);
        }
        out.push(InputFile { mtime_ns: t, ..old.clone() });
    }
    Ok(Some(out))
}

fn entry_path(out: &Path, drive: &str) -> PathBuf {
    out.join(DIR).join(format!("drive={}.json", partition_value(drive)))
}

/// Reads every entry of the manifest under `out`; an unreadable one is a warning (its drive is
/// then run as new).
pub fn load(out: &Path) -> (BTreeMap<String, Entry>, Vec<String>) {
    let mut entries = BTreeMap::new();
    let mut warnings = Vec::new();
    let Ok(dir) = fs::read_dir(out.join(DIR)) else { return (entries, warnings) };
    for e in dir.filter_map(|e| e.ok()) {
        let name = e.file_name().to_string_lossy().into_owned();
        if !name.starts_with("drive=") || !name.ends_with(".json") {
            continue;
        }
        match fs::read(e.path())
            .map_err(|e| e.to_string())
            .and_then(|b| serde_json::from_slice::<Entry>(&b).map_err(|e| e.to_string()))
        {
            Ok(entry) => {
                entries.insert(entry.drive.clone(), entry);
            }
            Err(err) => {
                warnings.push(format!("{}: unreadable manifest entry ({err}); the drive is redone", e.path().display()))
            }
        }
    }
    (entries, warnings)
}

/// Writes an entry atomically ([`crate::run::commit::write_file`]).
pub fn write(out: &Path, entry: &Entry) -> std::io::Result<()> {
    let mut bytes = serde_json::to_vec_pretty(entry).expect("json");
    bytes.push(b'\n');
    crate::run::commit::write_file(&entry_path(out, &entry.drive), &bytes)
}

/// Removes a drive's entry.
pub fn remove(out: &Path, drive: &str) -> std::io::Result<()> {
    match fs::remove_file(entry_path(out, drive)) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
        _ => Ok(()),
    }
}

/// An entry saying the drive was handed out (written before it is): its inputs as listed, not
/// hashed, and the partitions it had.
pub fn started(task: &DriveTask, old: Option<&Entry>, config: &str) -> Entry {
    let inputs = match remote_inputs(task) {
        Some(remote) => remote.into_iter().map(|f| InputFile { blake3: String::new(), ..f }).collect(),
        None => input_files(task)
            .unwrap_or_default()
            .into_iter()
            .map(|(path, m)| InputFile { bytes: m.len(), mtime_ns: mtime_ns(&m), blake3: String::new(), path })
            .collect(),
    };
    Entry {
        drive: task.id.clone(),
        dir: drive_dir(task),
        state: State::Started,
        config: config.into(),
        inputs,
        tables: old.map(|o| o.tables.clone()).unwrap_or_default(),
        issues: old.map_or(0, |o| o.issues),
        stats: Vec::new(),
        written_unix_ms: now_ms(),
        dashflow: env!("CARGO_PKG_VERSION").into(),
    }
}

/// A drive's inputs as this run read them ([`crate::run::commit::HashingReader`] for CAN logs,
/// [`crate::run::commit::RangeHasher`] for videos): a file read is recorded with the size and hash
/// of the bytes read. A file no reader hashed (metadata, notes) is
/// hashed now if its size and modification time are those the drive's `started` entry saw;
/// one that changed since is recorded as it was then, with no hash, so the next run redoes
/// the drive.
pub fn inputs_as_read(out: &Path, task: &DriveTask) -> std::io::Result<Vec<InputFile>> {
    if let Some(remote) = remote_inputs(task) {
        // Read at the listed ETags (`If-Match`): what was read is what was listed.
        return Ok(remote);
    }
    let started: Option<Entry> = fs::read(entry_path(out, &task.id))
        .ok()
        .and_then(|b| serde_json::from_slice::<Entry>(&b).ok())
        .filter(|e| e.state == State::Started);
    let at_start = |p: &Path| started.as_ref().and_then(|e| e.inputs.iter().find(|f| f.path == p).cloned());
    input_files(task)?
        .into_iter()
        .map(|(path, m)| {
            if let Some(r) = crate::run::commit::take_read(&path) {
                return Ok(InputFile { path, bytes: r.bytes, mtime_ns: r.mtime_ns, blake3: r.blake3 });
            }
            match at_start(&path) {
                Some(then) if then.bytes != m.len() || then.mtime_ns != mtime_ns(&m) => {
                    tracing::warn!(drive = %task.id, file = %path.display(), "changed while the drive ran: the next run redoes it");
                    Ok(InputFile { blake3: String::new(), ..then })
                }
                _ => Ok(InputFile { bytes: m.len(), mtime_ns: mtime_ns(&m), blake3: hash_file(&path)?, path }),
            }
        })
        .collect()
}

/// The entry of a drive every table has committed: its inputs as read ([`inputs_as_read`]),
/// its partitions as they are on disk, and its part of the dataset statistics, gathered by
/// the tables as its rows passed (`stats::Kind::add`).
pub fn committed(
    out: &Path,
    task: &DriveTask,
    config: &str,
    issues: usize,
    stats: Vec<(crate::domain::stats::Key, crate::domain::stats::Part)>,
) -> std::io::Result<Entry> {
    let mut tables = partitions(out, &task.id);
    tables.extend(crate::run::delta::take_committed(&task.id).into_iter().map(|c| Partition {
        path: c.partition,
        files: c.files,
        delta: Some(c.table),
    }));
    tables.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(Entry {
        drive: task.id.clone(),
        dir: drive_dir(task),
        state: State::Committed,
        config: config.into(),
        inputs: inputs_as_read(out, task)?,
        tables,
        issues,
        stats,
        written_unix_ms: now_ms(),
        dashflow: env!("CARGO_PKG_VERSION").into(),
    })
}

/// The partition folders of `drive` under every table of `out`: `T/drive=X`,
/// `T/<column>=<v>/drive=X` and an export's `_staging/<export>/drive=X`, with their files, in
/// path order. Delta tables (folders with a `_delta_log`) are not folders of partitions: their
/// logs say what they hold ([`output_unchanged`]).
pub fn partitions(out: &Path, drive: &str) -> Vec<Partition> {
    let name = format!("drive={}", partition_value(drive));
    let subdirs = |d: &Path| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = fs::read_dir(d)
            .map(|rd| rd.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_dir()).collect())
            .unwrap_or_default();
        v.sort();
        v
    };
    let mut found = Vec::new();
    for table in subdirs(out) {
        let t = table.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        if t == crate::run::commit::STAGING {
            // `_staging/<export>/drive=X`.
            found.extend(subdirs(&table).into_iter().filter_map(|export| partition(out, &export.join(&name))));
            continue;
        }
        if t == DIR || t == crate::domain::stats::DIR || t.starts_with('.') || table.join("_delta_log").is_dir() {
            continue;
        }
        let mut candidates = vec![table.join(&name)];
        for level in subdirs(&table) {
            let l = level.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if l.contains('=') && !l.starts_with("drive=") && !l.starts_with('.') {
                candidates.push(level.join(&name));
            }
        }
        found.extend(candidates.iter().filter_map(|c| partition(out, c)));
    }
    found.sort_by(|a, b| a.path.cmp(&b.path));
    found
}

/// The partition at `dir`, if it is a folder, with its files.
fn partition(out: &Path, dir: &Path) -> Option<Partition> {
    if !dir.is_dir() {
        return None;
    }
    let mut files: Vec<(String, u64)> = fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .filter_map(|e| Some((e.file_name().to_string_lossy().into_owned(), e.metadata().ok()?.len())))
                .collect()
        })
        .unwrap_or_default();
    files.sort();
    let rel = dir.strip_prefix(out).unwrap_or(dir).to_string_lossy().into_owned();
    Some(Partition { path: rel, files, delta: None })
}

/// Whether what the tables hold of a drive is what its entry recorded: its partition folders,
/// and its files in each Delta table (read from the table's log).
pub fn output_unchanged(out: &Path, entry: &Entry) -> bool {
    let (delta, local): (Vec<&Partition>, Vec<&Partition>) = entry.tables.iter().partition(|p| p.delta.is_some());
    let found = partitions(out, &entry.drive);
    if found.iter().collect::<Vec<_>>() != local {
        return false;
    }
    let mut tables: BTreeMap<&str, Vec<(String, u64)>> = BTreeMap::new();
    for p in &delta {
        tables.entry(p.delta.as_deref().expect("delta")).or_default().extend(p.files.iter().cloned());
    }
    tables.into_iter().all(|(location, mut files)| {
        let now = crate::run::delta::open(location).and_then(|t| t.files_of(&entry.drive));
        files.sort();
        now.is_ok_and(|mut now| {
            now.sort();
            now == files
        })
    })
}

/// The Delta tables an entry records the drive in.
fn delta_tables(entry: &Entry) -> Vec<&str> {
    let mut v: Vec<&str> = entry.tables.iter().filter_map(|p| p.delta.as_deref()).collect();
    v.dedup();
    v
}

/// Removes a drive's partitions from every table (each folder renamed to a hidden one first,
/// so a reader sees all of it or none; from a Delta table, in one commit that removes its
/// files) and its entry. Returns the partitions removed.
pub fn remove_drive(out: &Path, entry: &Entry) -> std::io::Result<Vec<String>> {
    let drive = &entry.drive;
    let parts = partitions(out, drive);
    let dirs: Vec<PathBuf> = parts.iter().map(|p| out.join(&p.path)).collect();
    crate::run::commit::remove_dirs(&dirs)?;
    let mut removed: Vec<String> = parts.into_iter().map(|p| p.path).collect();
    for location in delta_tables(entry) {
        crate::run::delta::open(location)
            .and_then(|t| t.commit_drive(drive, &[], None, &[]))
            .map_err(|e| std::io::Error::other(e.to_string()))?;
        removed.push(location.to_string());
    }
    remove(out, drive)?;
    Ok(removed)
}

/// Sorts the drives found into those to run and those to skip, against the manifest of the
/// output `out`; `config` gives a drive's fingerprint (`Pipeline::drive_fingerprint`).
pub fn decide(
    out: &Path,
    tasks: Vec<DriveTask>,
    mut entries: BTreeMap<String, Entry>,
    config: &dyn Fn(&str) -> String,
    opts: Options,
) -> Decision {
    let mut d = Decision::default();
    for task in tasks {
        let config = config(&task.id);
        let config = config.as_str();
        let Some(entry) = entries.remove(&task.id) else {
            if opts.only_failed {
                d.pending.push(task.id);
            } else {
                d.run.push((task, Why::New));
            }
            continue;
        };
        let unchanged = match same_inputs(&entry, &task) {
            Ok(s) => s,
            Err(e) => {
                d.warnings.push(format!("{}: cannot compare with the manifest ({e}); redone", task.dir.display()));
                None
            }
        };
        let why = if entry.state == State::Started {
            Some(Why::Unfinished)
        } else if opts.force {
            Some(Why::Forced)
        } else if opts.only_failed {
            (entry.issues > 0).then_some(Why::Failed)
        } else if unchanged.is_none() {
            Some(Why::InputsChanged)
        } else if entry.config != config {
            Some(Why::ConfigChanged)
        } else if !output_unchanged(out, &entry) {
            Some(Why::OutputChanged)
        } else {
            None
        };
        match why {
            Some(why) => d.run.push((task, why)),
            None if opts.only_failed && (unchanged.is_none() || entry.config != config) => d.pending.push(task.id),
            None => {
                let inputs = unchanged.expect("unchanged");
                if inputs != entry.inputs {
                    d.touched.push(Entry { inputs, ..entry });
                }
                d.skipped.push(task.id);
            }
        }
    }
    // Entries of drives not found: gone if none of their files exists any more (a drive left
    // out by `include` is kept).
    for (_, e) in entries {
        let gone =
            if e.inputs.is_empty() { !still_there(&e.dir) } else { !e.inputs.iter().any(|f| still_there(&f.path)) };
        if gone {
            d.gone.push(e);
        }
    }
    d
}

/// The fingerprint of what a pipeline does to a drive: its stages' settings (canonical: keys
/// sorted), how drives are read (layout, globs, metadata file), the content of every file a
/// setting names (DBC files, models, rule files), and the dashflow version. Output folder,
/// drives folder and worker counts are not part of it.
pub fn fingerprint(stages: &Node, drives: &DrivesSpec, dir: &Path) -> String {
    let mut h = blake3::Hasher::new();
    h.update(env!("CARGO_PKG_VERSION").as_bytes());
    let layout = match drives.layout {
        DriveLayout::Folders => "folders",
        DriveLayout::Files => "files",
    };
    let d = serde_json::json!([layout, drives.can, drives.video, drives.metadata]);
    h.update(d.to_string().as_bytes());
    let mut files = BTreeMap::new();
    h.update(canonical(stages, dir, &mut files).as_bytes());
    for (path, hash) in files {
        h.update(format!("\n{}={hash}", path.display()).as_bytes());
    }
    h.finalize().to_hex().to_string()
}

/// A node as canonical text (mappings sorted by key); files named by scalar values are
/// collected with their hashes.
fn canonical(node: &Node, dir: &Path, files: &mut BTreeMap<PathBuf, String>) -> String {
    match &node.kind {
        NodeKind::Scalar { value, plain } => {
            let path = value.split('#').next().unwrap_or(value);
            if !path.is_empty() && path.len() < 4096 {
                let p = if Path::new(path).is_absolute() { PathBuf::from(path) } else { dir.join(path) };
                if p.is_file() {
                    let hash = hash_file(&p).unwrap_or_else(|e| format!("unreadable: {e}"));
                    files.insert(crate::config::normalize(&p), hash);
                }
            }
            serde_json::json!([value, plain]).to_string()
        }
        NodeKind::Seq(items) => {
            let parts: Vec<String> = items.iter().map(|n| canonical(n, dir, files)).collect();
            format!("[{}]", parts.join(","))
        }
        NodeKind::Map(entries) => {
            let mut parts: Vec<String> = entries
                .iter()
                .map(|(k, v)| format!("{}:{}", canonical(k, dir, files), canonical(v, dir, files)))
                .collect();
            parts.sort();
            format!("{{{}}}", parts.join(","))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn task(dir: &Path, id: &str) -> DriveTask {
        DriveTask::local(id, dir.join(id), Vec::new(), 0)
    }

    fn drive(root: &Path, id: &str, files: &[(&str, &str)]) -> DriveTask {
        fs::create_dir_all(root.join(id)).unwrap();
        for (n, text) in files {
            fs::write(root.join(id).join(n), text).unwrap();
        }
        task(root, id)
    }

    #[test]
    fn a_drive_is_skipped_only_when_its_inputs_and_the_configuration_are_unchanged() {
        let tmp = tempfile::tempdir().unwrap();
        let (root, out) = (tmp.path().join("drives"), tmp.path().join("out"));
        let a = drive(&root, "a", &[("log.csv", "1,2,3\n"), ("drive.json", "{}")]);
        let b = drive(&root, "b", &[("log.csv", "4,5,6\n")]);
        let decide_now = |opts| {
            let (entries, w) = load(&out);
            assert!(w.is_empty(), "{w:?}");
            let d = decide(&out, vec![a.clone(), b.clone()], entries, &|_| "cfg".into(), opts);
            let run: Vec<(String, Why)> = d.run.iter().map(|(t, w)| (t.id.clone(), *w)).collect();
            (run, d)
        };
        assert_eq!(decide_now(Options::default()).0, vec![("a".into(), Why::New), ("b".into(), Why::New)]);
        for t in [&a, &b] {
            write(&out, &started(t, None, "cfg")).unwrap();
        }
        assert_eq!(decide_now(Options::default()).0[0].1, Why::Unfinished);
        write(&out, &committed(&out, &a, "cfg", 0, Vec::new()).unwrap()).unwrap();
        write(&out, &committed(&out, &b, "cfg", 2, Vec::new()).unwrap()).unwrap();
        let (run, d) = decide_now(Options::default());
        assert!(run.is_empty());
        assert_eq!(d.skipped, vec!["a".to_string(), "b".into()]);
        // Touched, same content: still skipped, the entry refreshed.
        let f = fs::File::options().write(true).open(root.join("a/log.csv")).unwrap();
        f.set_modified(SystemTime::now() + std::time::Duration::from_secs(5)).unwrap();
        let (run, d) = decide_now(Options::default());
        assert!(run.is_empty());
        assert_eq!(d.touched.len(), 1);
        // Same size, other content.
        fs::write(root.join("a/log.csv"), "1,2,4\n").unwrap();
        assert_eq!(decide_now(Options::default()).0, vec![("a".into(), Why::InputsChanged)]);
        write(&out, &committed(&out, &a, "cfg", 0, Vec::new()).unwrap()).unwrap();
        // A new file is a change too.
        fs::write(root.join("a/notes.txt"), "x").unwrap();
        assert_eq!(decide_now(Options::default()).0, vec![("a".into(), Why::InputsChanged)]);
        write(&out, &committed(&out, &a, "cfg", 0, Vec::new()).unwrap()).unwrap();
        // Another configuration redoes both; --only-failed only the one with issues.
        let d = decide(&out, vec![a.clone(), b.clone()], load(&out).0, &|_| "other".into(), Options::default());
        assert_eq!(d.run.iter().map(|(_, w)| *w).collect::<Vec<_>>(), vec![Why::ConfigChanged; 2]);
        let (run, _) = decide_now(Options { only_failed: true, ..Default::default() });
        assert_eq!(run, vec![("b".into(), Why::Failed)]);
        let (run, _) = decide_now(Options { force: true, ..Default::default() });
        assert_eq!(run.len(), 2);
        // A drive whose folder is gone; one only left out is kept.
        fs::remove_dir_all(root.join("b")).unwrap();
        // Output changed by hand.
        fs::create_dir_all(out.join("t/drive=a")).unwrap();
        let d = decide(&out, vec![a.clone()], load(&out).0, &|_| "cfg".into(), Options::default());
        assert_eq!(d.run.iter().map(|(_, w)| *w).collect::<Vec<_>>(), vec![Why::OutputChanged]);
        let d = decide(&out, vec![], load(&out).0, &|_| "cfg".into(), Options::default());
        assert_eq!(d.gone.iter().map(|e| e.drive.as_str()).collect::<Vec<_>>(), vec!["b"]);
    }

    #[test]
    fn partitions_are_found_under_every_table_and_removed_whole() {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path();
        for p in
            ["frames/drive=d%201", "clips/split=train/drive=d%201", "_staging/lerobot/drive=d%201", "frames/drive=e"]
        {
            fs::create_dir_all(out.join(p)).unwrap();
            fs::write(out.join(p).join("part-0.parquet"), "x").unwrap();
        }
        let t = DriveTask::local("d 1", out, Vec::new(), 0);
        let entry = started(&t, None, "c");
        write(out, &entry).unwrap();
        let found: Vec<String> = partitions(out, "d 1").into_iter().map(|p| p.path).collect();
        assert_eq!(found, vec!["_staging/lerobot/drive=d%201", "clips/split=train/drive=d%201", "frames/drive=d%201"]);
        assert_eq!(remove_drive(out, &entry).unwrap().len(), 3);
        assert!(partitions(out, "d 1").is_empty());
        assert!(out.join("frames/drive=e").is_dir());
        assert!(load(out).0.is_empty());
    }

    #[test]
    fn the_fingerprint_follows_settings_and_named_files_not_key_order() {
        let tmp = tempfile::tempdir().unwrap();
        fs::write(tmp.path().join("car.dbc"), "VERSION \"\"").unwrap();
        let spec = |text: &str| crate::config::yaml::parse(text).unwrap().unwrap();
        let drives = DrivesSpec {
            path: tmp.path().into(),
            can: vec!["*.csv".into()],
            video: vec![],
            metadata: "drive.json".into(),
            include: vec![],
            layout: DriveLayout::Folders,
        };
        let f = |t: &str| fingerprint(&spec(t), &drives, tmp.path());
        let a = f("- {id: d, type: can_decode, dbc: car.dbc, signals: [a, b]}");
        assert_eq!(a, f("- {type: can_decode, id: d, signals: [a, b], dbc: car.dbc}"));
        assert_ne!(a, f("- {id: d, type: can_decode, dbc: car.dbc, signals: [b, a]}"));
        fs::write(tmp.path().join("car.dbc"), "VERSION \"2\"").unwrap();
        assert_ne!(a, f("- {id: d, type: can_decode, dbc: car.dbc, signals: [a, b]}"));
        let other = DrivesSpec { path: "/elsewhere".into(), include: vec!["x*".into()], ..drives.clone() };
        assert_eq!(
            fingerprint(&spec("- {id: d}"), &drives, tmp.path()),
            fingerprint(&spec("- {id: d}"), &other, tmp.path()),
            "where the drives are and which are included is not configuration"
        );
    }
}
