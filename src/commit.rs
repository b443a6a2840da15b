//! The commit protocol: how anything a run writes reaches the output folder. Every writer
//! (the Parquet tables, the quarantine, the manifest, the statistics, the LeRobot export) goes
//! through here, so that one set of rules holds for all of them:
//!
//! - **One run per output.** A run holds an exclusive lock on `OUT/.dashflow.lock` (`flock`,
//!   released by the kernel when the process dies, however it dies) for as long as it writes.
//!   A second run refuses with the holder's pid, or waits for it ([`lock_output`]).
//! - **Temporary names.** What is being written lives under a hidden name beside its final
//!   place: `.NAME.tmp-PID` ([`tmp_path`]); what is being replaced is moved to `.NAME.old-PID`;
//!   a tree being rebuilt is built at `.NAME.build-PID`. Nothing else in the output starts
//!   with a dot and holds one of these tags, so the leftovers of a killed run are recognised
//!   by name and removed by the next run ([`clean_leftovers`]), which holds the lock and so
//!   knows that no other writer is using them.
//! - **Atomic swaps.** A folder replaces another in one `renameat2(RENAME_EXCHANGE)`
//!   ([`replace_dir`]): a reader sees the old tree or the new, never a mix, whatever the tree
//!   holds (a drive's part files, or a whole LeRobot dataset). A file is written, synced and
//!   renamed over the old one ([`write_file`]).
//!
//! The manifest (`manifest`) says which drives are committed; an entry is written after every
//! table holds the drive, so a kill at any point leaves the drive marked for another try.

use std::fs::{self, File};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

/// The lock file, in the output folder.
pub const LOCK_FILE: &str = ".dashflow.lock";

/// The tags of temporary names.
const TAGS: [&str; 3] = [".tmp-", ".old-", ".build-"];

/// Why the output cannot be locked.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LockError {
    /// Another run holds it.
    #[error(
        "{path}: another dashflow run is writing this output ({holder}); wait for it to end, or pass --wait to queue behind it"
    )]
    Busy {
        /// The output folder.
        path: PathBuf,
        /// What the holder wrote into the lock file (its pid, command and start time).
        holder: String,
    },
    /// The lock file cannot be opened or locked.
    #[error("{path}: {source}")]
    Io {
        /// The lock file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

/// The exclusive right to write an output folder, for as long as it is held.
#[derive(Debug)]
pub struct OutputLock {
    file: File,
    path: PathBuf,
}

impl OutputLock {
    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for OutputLock {
    fn drop(&mut self) {
        // The holder's line goes; the file stays (removing it would race a waiting run that
        // already opened it).
        let _ = self.file.set_len(0);
        let _ = rustix::fs::flock(&self.file, rustix::fs::FlockOperation::Unlock);
    }
}

/// Takes the output's lock: at once, or with `wait` once the run holding it ends (logged).
pub fn lock_output(out: &Path, wait: bool) -> Result<OutputLock, LockError> {
    use rustix::fs::{FlockOperation, flock};
    let path = out.join(LOCK_FILE);
    let ioe = |source| LockError::Io { path: path.clone(), source };
    fs::create_dir_all(out).map_err(ioe)?;
    let mut file = File::options().read(true).write(true).create(true).truncate(false).open(&path).map_err(ioe)?;
    match flock(&file, FlockOperation::NonBlockingLockExclusive) {
        Ok(()) => {}
        Err(rustix::io::Errno::WOULDBLOCK) => {
            let holder = holder(&mut file);
            if !wait {
                return Err(LockError::Busy { path: out.to_path_buf(), holder });
            }
            tracing::warn!("{}: waiting for the run writing this output ({holder})", out.display());
            flock(&file, FlockOperation::LockExclusive).map_err(|e| ioe(e.into()))?;
        }
        Err(e) => return Err(ioe(e.into())),
    }
    let line = format!(
        "pid {} ({}) since {} ms after the Unix epoch\n",
        std::process::id(),
        std::env::args().collect::<Vec<_>>().join(" "),
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis())
    );
    file.set_len(0).map_err(ioe)?;
    file.rewind().map_err(ioe)?;
    file.write_all(line.as_bytes()).map_err(ioe)?;
    Ok(OutputLock { file, path })
}

fn holder(file: &mut File) -> String {
    let mut s = String::new();
    let _ = file.rewind().and_then(|_| file.read_to_string(&mut s));
    let s = s.trim();
    if s.is_empty() { "its pid is not written yet".into() } else { s.to_string() }
}

/// The temporary name of `name` beside it, in `dir`: `dir/.NAME.tmp-PID`.
pub fn tmp_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!(".{name}.tmp-{}", std::process::id()))
}

/// Where a tree replaced at `dest` is moved before it is removed: `.NAME.old-PID[-k]`.
fn old_path(dest: &Path, k: usize) -> PathBuf {
    let name = dest.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    dest.with_file_name(format!(".{name}.old-{}-{k}", std::process::id()))
}

/// Where a tree that replaces `dest` whole is built: `.NAME.build-PID`, beside it.
pub fn build_path(dest: &Path) -> PathBuf {
    let name = dest.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    dest.with_file_name(format!(".{name}.build-{}", std::process::id()))
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> std::io::Error + '_ {
    move |e| std::io::Error::new(e.kind(), format!("{}: {e}", path.display()))
}

/// Puts the folder `src` at `dest` in one step: a plain rename where `dest` does not exist
/// yet, else an exchange of the two folders (a reader sees the old tree or the new, never
/// neither, never a mix), after which the old tree, now at `src`, is removed. On a file system
/// without `renameat2`, the old folder is moved aside first.
pub fn replace_dir(src: &Path, dest: &Path) -> std::io::Result<()> {
    use rustix::fs::{CWD, RenameFlags, renameat_with};
    if let Some(parent) = dest.parent() {
        fs::create_dir_all(parent).map_err(io(parent))?;
    }
    if fs::symlink_metadata(dest).is_ok_and(|m| !m.is_dir()) {
        let e = std::io::Error::new(std::io::ErrorKind::AlreadyExists, "something other than a folder is in the way");
        return Err(io(dest)(e));
    }
    match renameat_with(CWD, src, CWD, dest, RenameFlags::NOREPLACE) {
        Ok(()) => return Ok(()),
        Err(rustix::io::Errno::EXIST) | Err(rustix::io::Errno::NOTEMPTY) => {}
        Err(rustix::io::Errno::INVAL) | Err(rustix::io::Errno::NOSYS) => return replace_dir_fallback(src, dest),
        Err(e) => return Err(io(dest)(e.into())),
    }
    match renameat_with(CWD, src, CWD, dest, RenameFlags::EXCHANGE) {
        Ok(()) => {
            // The old tree is now at `src`, a temporary name: a kill before it is gone leaves
            // a leftover the next run removes.
            fs::remove_dir_all(src).map_err(io(src))
        }
        Err(rustix::io::Errno::INVAL) | Err(rustix::io::Errno::NOSYS) => replace_dir_fallback(src, dest),
        Err(e) => Err(io(dest)(e.into())),
    }
}

fn replace_dir_fallback(src: &Path, dest: &Path) -> std::io::Result<()> {
    let old = old_path(dest, 0);
    if dest.exists() {
        fs::rename(dest, &old).map_err(io(dest))?;
    }
    fs::rename(src, dest).map_err(io(src))?;
    if old.exists() {
        fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    Ok(())
}

/// Removes the folders `dirs` so that a reader sees each whole or gone: each is renamed to a
/// temporary name first, then removed.
pub fn remove_dirs(dirs: &[PathBuf]) -> std::io::Result<()> {
    for (k, dir) in dirs.iter().enumerate() {
        let old = old_path(dir, k);
        fs::rename(dir, &old).map_err(io(dir))?;
        fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    Ok(())
}

/// Writes a file atomically: a temporary file beside it, synced, renamed over the old one.
pub fn write_file(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    fs::create_dir_all(dir).map_err(io(dir))?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = tmp_path(dir, &name);
    let mut f = File::create(&tmp).map_err(io(&tmp))?;
    f.write_all(bytes).map_err(io(&tmp))?;
    f.sync_all().map_err(io(&tmp))?;
    fs::rename(&tmp, path).map_err(io(&tmp))
}

/// Whether a name is a temporary one of this protocol.
pub fn is_temporary(name: &str) -> bool {
    name.starts_with('.') && TAGS.iter().any(|t| name.contains(t))
}

/// Removes what a killed run left under the output `root`: every temporary name
/// ([`is_temporary`]) at the top, in a table folder, in a hidden or `_` folder below one (the
/// manifest, the statistics, the staging of an export), never inside a partition. Call it
/// holding the output's lock. Returns what was removed.
pub fn clean_leftovers(root: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut removed = Vec::new();
    clean_level(root, 3, true, &mut removed)?;
    Ok(removed)
}

fn clean_level(dir: &Path, depth: usize, top: bool, removed: &mut Vec<PathBuf>) -> std::io::Result<()> {
    let Ok(entries) = fs::read_dir(dir) else { return Ok(()) };
    for entry in entries.filter_map(|e| e.ok()) {
        let name = entry.file_name().to_string_lossy().into_owned();
        let path = entry.path();
        let is_dir = entry.file_type().is_ok_and(|t| t.is_dir());
        if is_temporary(&name) {
            if is_dir {
                fs::remove_dir_all(&path)?
            } else {
                fs::remove_file(&path)?
            }
            removed.push(path);
        } else if is_dir && depth > 1 && (top || name.starts_with('.') || name.starts_with('_') || dir_is_staging(dir))
        {
            // Tables at the top; below a table only its hidden and `_` folders and what a
            // staging folder holds, never the partitions themselves.
            clean_level(&path, depth - 1, false, removed)?;
        }
    }
    Ok(())
}

fn dir_is_staging(dir: &Path) -> bool {
    dir.file_name().is_some_and(|n| n == STAGING)
}

/// The folder under the output where exports stage their drives (`_staging/<export>/drive=X`).
pub const STAGING: &str = "_staging";

/// The staging folder of an export whose tree is `root`, under the output `out`: one folder
/// level named after the root's path (a partition value, so any path gives one name).
pub fn staging_dir(out: &Path, root: &Path) -> PathBuf {
    let rel = root.strip_prefix(out).unwrap_or(root).to_string_lossy().into_owned();
    out.join(STAGING).join(crate::drive::partition_value(&rel))
}

/// What a reader saw of an input file, read to its end: what the manifest records for it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReadRecord {
    /// Bytes read.
    pub bytes: u64,
    /// BLAKE3 of those bytes (hex).
    pub blake3: String,
    /// The file's modification time when it was opened, in ns since the Unix epoch.
    pub mtime_ns: i64,
}

fn reads() -> &'static std::sync::Mutex<std::collections::HashMap<PathBuf, ReadRecord>> {
    static READS: std::sync::OnceLock<std::sync::Mutex<std::collections::HashMap<PathBuf, ReadRecord>>> =
        std::sync::OnceLock::new();
    READS.get_or_init(Default::default)
}

/// The record of `path` read to its end by this process since the last [`forget_reads`] of
/// its drive, taken out.
pub fn take_read(path: &Path) -> Option<ReadRecord> {
    reads().lock().expect("reads").remove(path)
}

/// Forgets what was read of a drive's files (a drive about to be read): `files` when the
/// drive lists them (the `files` layout, where `dir` is shared), else those under `dir`.
pub fn forget_reads(dir: &Path, files: &[PathBuf]) {
    let mut reads = reads().lock().expect("reads");
    if files.is_empty() { reads.retain(|p, _| !p.starts_with(dir)) } else { reads.retain(|p, _| !files.contains(p)) }
}

/// A file being read, hashed as its bytes pass: when it is read to its end, its size and hash
/// as read are recorded for the manifest ([`take_read`]), so that a file that grows or
/// changes while the run reads it is recorded as it was read, and redone by the next run. A
/// reader that stops before the end records nothing (the manifest then hashes the file).
pub struct HashingReader {
    file: File,
    path: PathBuf,
    hasher: blake3::Hasher,
    bytes: u64,
    mtime_ns: i64,
    done: bool,
}

impl HashingReader {
    /// Opens `path`.
    pub fn open(path: &Path) -> std::io::Result<Self> {
        let file = File::open(path)?;
        let mtime_ns = file
            .metadata()?
            .modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_nanos() as i64);
        Ok(Self { file, path: path.into(), hasher: blake3::Hasher::new(), bytes: 0, mtime_ns, done: false })
    }
}

impl Read for HashingReader {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.file.read(buf)?;
        if n == 0 && !self.done && !buf.is_empty() {
            self.done = true;
            let record = ReadRecord {
                bytes: self.bytes,
                blake3: self.hasher.finalize().to_hex().to_string(),
                mtime_ns: self.mtime_ns,
            };
            reads().lock().expect("reads").insert(self.path.clone(), record);
        }
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_one_output_is_refused_with_the_holders_pid_and_given_once_released() {
        let tmp = tempfile::tempdir().unwrap();
        let first = lock_output(tmp.path(), false).unwrap();
        let err = lock_output(tmp.path(), false).unwrap_err().to_string();
        assert!(err.contains(&format!("pid {}", std::process::id())), "{err}");
        assert!(err.contains("--wait"), "{err}");
        // A waiting one gets it when the first is released.
        let path = tmp.path().to_path_buf();
        let waiter = std::thread::spawn(move || lock_output(&path, true).map(|_| ()));
        std::thread::sleep(std::time::Duration::from_millis(100));
        assert!(!waiter.is_finished());
        drop(first);
        waiter.join().unwrap().unwrap();
        lock_output(tmp.path(), false).unwrap();
    }

    #[test]
    fn leftovers_of_a_killed_run_are_cleaned_and_nothing_else() {
        let tmp = tempfile::tempdir().unwrap();
        let dirs = [
            "t/.drive=a.tmp-123",
            "t/.drive=b.old-9-0",
            "t/drive=c",
            "t/split=x/drive=c",
            "_staging/lerobot/.drive=e.tmp-4",
            "_staging/lerobot/drive=f",
            ".lerobot.build-77",
            "lerobot/meta",
            "lerobot/.build-12",
        ];
        for d in dirs {
            fs::create_dir_all(tmp.path().join(d)).unwrap();
        }
        fs::create_dir_all(tmp.path().join("_manifest")).unwrap();
        fs::write(tmp.path().join("_manifest/.drive=c.json.tmp-5"), "{").unwrap();
        fs::write(tmp.path().join("_manifest/drive=c.json"), "{}").unwrap();
        fs::write(tmp.path().join("t/._dataset.json.tmp-5"), "{").unwrap();
        let mut removed: Vec<String> = clean_leftovers(tmp.path())
            .unwrap()
            .iter()
            .map(|p| p.strip_prefix(tmp.path()).unwrap().to_string_lossy().into_owned())
            .collect();
        removed.sort();
        assert_eq!(
            removed,
            [
                ".lerobot.build-77",
                "_manifest/.drive=c.json.tmp-5",
                "_staging/lerobot/.drive=e.tmp-4",
                "lerobot/.build-12",
                "t/._dataset.json.tmp-5",
                "t/.drive=a.tmp-123",
                "t/.drive=b.old-9-0",
            ]
        );
        for kept in
            ["t/drive=c", "t/split=x/drive=c", "_staging/lerobot/drive=f", "lerobot/meta", "_manifest/drive=c.json"]
        {
            assert!(tmp.path().join(kept).exists(), "{kept}");
        }
    }

    #[test]
    fn a_tree_is_replaced_whole_in_one_exchange() {
        let tmp = tempfile::tempdir().unwrap();
        let dest = tmp.path().join("ds");
        for (k, files) in [vec!["a", "b"], vec!["c"]].into_iter().enumerate() {
            let build = build_path(&dest);
            fs::create_dir_all(build.join("meta")).unwrap();
            for f in &files {
                fs::write(build.join("meta").join(f), k.to_string()).unwrap();
            }
            replace_dir(&build, &dest).unwrap();
            let mut names: Vec<String> = fs::read_dir(dest.join("meta"))
                .unwrap()
                .map(|e| e.unwrap().file_name().into_string().unwrap())
                .collect();
            names.sort();
            assert_eq!(names, files);
        }
        let left: Vec<_> = fs::read_dir(tmp.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left, vec![std::ffi::OsString::from("ds")]);
    }

    #[test]
    fn a_file_read_to_its_end_is_recorded_as_read_not_as_it_is_later() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("log.csv");
        fs::write(&path, "first\n").unwrap();
        let mut r = HashingReader::open(&path).unwrap();
        let mut text = String::new();
        r.read_to_string(&mut text).unwrap();
        fs::write(&path, "first\nappended\n").unwrap();
        let got = take_read(&path).expect("read to its end");
        assert_eq!(got.bytes, 6);
        assert_eq!(got.blake3, blake3::hash(b"first\n").to_hex().to_string());
        assert_eq!(take_read(&path), None);
        // Stopped before the end: nothing recorded.
        let mut r = HashingReader::open(&path).unwrap();
        r.read_exact(&mut [0u8; 3]).unwrap();
        drop(r);
        assert_eq!(take_read(&path), None);
    }

    #[test]
    fn staging_folders_have_one_level_per_export() {
        let out = Path::new("/o");
        assert_eq!(staging_dir(out, Path::new("/o/lerobot")), Path::new("/o/_staging/lerobot"));
        assert_eq!(staging_dir(out, Path::new("/o/ds/lr")), Path::new("/o/_staging/ds%2Flr"));
    }
}
