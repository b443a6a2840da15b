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
    out.join(STAGING).join(crate::run::drive::partition_value(&rel))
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
    /// Of those bytes, the ones no reader asked for, read from the file at the end (boxes a
    /// demuxer skips).
    pub unread: u64,
}

fn reads() -> &'static std::sync::Mutex<std::collections::HashMap<PathBuf, ReadRecord>> {
    static READS: std::sync::OnceLock<std::sync::Mutex<std::collections::HashMap<PathBuf, ReadRecord>>> =
        std::sync::OnceLock::new();
    READS.get_or_init(Default::default)
}

type Ranges = std::collections::HashMap<PathBuf, std::sync::Arc<std::sync::Mutex<RangeHasher>>>;

fn ranges() -> &'static std::sync::Mutex<Ranges> {
    static RANGES: std::sync::OnceLock<std::sync::Mutex<Ranges>> = std::sync::OnceLock::new();
    RANGES.get_or_init(Default::default)
}

/// The record of `path` as this process read it since the last [`begin_reads`] of its
/// drive, taken out: read to its end by a [`HashingReader`], or in ranges through a
/// [`RangeHasher`] (whose bytes no reader asked for are read now, from the file).
pub fn take_read(path: &Path) -> Option<ReadRecord> {
    if let Some(r) = reads().lock().expect("reads").remove(path) {
        return Some(r);
    }
    let hasher = ranges().lock().expect("ranges").remove(path)?;
    let hasher = std::mem::replace(&mut *hasher.lock().expect("range hasher"), RangeHasher::new(0, 0));
    match hasher.finish(path) {
        Ok(r) => Some(r),
        Err(e) => {
            tracing::warn!(file = %path.display(), "cannot finish the hash of the bytes read: {e}");
            None
        }
    }
}

/// A drive's folder and files, as [`begin_reads`] names them.
type DriveFiles = (PathBuf, Vec<PathBuf>);

/// The drives whose reads are recorded.
fn recorded() -> &'static std::sync::Mutex<Vec<DriveFiles>> {
    static RECORDED: std::sync::OnceLock<std::sync::Mutex<Vec<DriveFiles>>> = std::sync::OnceLock::new();
    RECORDED.get_or_init(Default::default)
}

/// Whether `path` is a file of the drive (`files` when the drive lists them, as in the
/// `files` layout where `dir` is shared; else those under `dir`).
fn of_drive(path: &Path, dir: &Path, files: &[PathBuf]) -> bool {
    if files.is_empty() { path.starts_with(dir) } else { files.iter().any(|f| f == path) }
}

/// Forgets what was read of a drive's files.
fn forget_reads(dir: &Path, files: &[PathBuf]) {
    reads().lock().expect("reads").retain(|p, _| !of_drive(p, dir, files));
    ranges().lock().expect("ranges").retain(|p, _| !of_drive(p, dir, files));
}

/// Starts recording the reads of a drive's files (the drive is handed to this process, and
/// its manifest entry will say how its files were read): what was read before is forgotten.
pub fn begin_reads(dir: &Path, files: &[PathBuf]) {
    forget_reads(dir, files);
    recorded().lock().expect("recorded").push((dir.to_path_buf(), files.to_vec()));
}

/// Stops recording the reads of a drive's files (its entry is written, or it failed).
pub fn end_reads(dir: &Path, files: &[PathBuf]) {
    forget_reads(dir, files);
    recorded().lock().expect("recorded").retain(|(d, f)| !(d == dir && f == files));
}

/// The [`RangeHasher`] of `path` for this process (one for every reader of the file: a file
/// decoded in parallel chunks is read by several), made when first asked for; `None` for a
/// file of no drive whose reads are recorded ([`begin_reads`]).
pub fn range_hasher(path: &Path) -> Option<std::sync::Arc<std::sync::Mutex<RangeHasher>>> {
    if !recorded().lock().expect("recorded").iter().any(|(d, f)| of_drive(path, d, f)) {
        return None;
    }
    let mut ranges = ranges().lock().expect("ranges");
    if let Some(h) = ranges.get(path) {
        return Some(h.clone());
    }
    let m = fs::metadata(path).ok()?;
    let h = std::sync::Arc::new(std::sync::Mutex::new(RangeHasher::new(m.len(), mtime_ns(&m))));
    ranges.insert(path.to_path_buf(), h.clone());
    Some(h)
}

/// A file's modification time, in ns since the Unix epoch (0 where the system has none).
pub fn mtime_ns(m: &fs::Metadata) -> i64 {
    m.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok()).map_or(0, |d| d.as_nanos() as i64)
}

/// A block being filled: its bytes, and the spans of them seen (sorted, disjoint).
type OpenBlock = (Vec<u8>, Vec<(usize, usize)>);

/// Bytes per block of a [`RangeHasher`]: a power of two of BLAKE3 chunks.
const BLOCK: u64 = 1 << 20;

/// The BLAKE3 of a file whose bytes are read in ranges, in any order and more than once
/// (GStreamer's MP4 demuxer reads the index at the end of a file before its data): the hash of
/// the file read whole, from 1 MiB blocks each hashed once its bytes have all been seen, as
/// subtrees of BLAKE3's tree, merged at the end. What no reader asked for (a box a demuxer
/// skips) is read from the file at the end; bytes past the size the file had when first
/// opened are not part of it (a file that grew is recorded at its size then, and redone).
#[derive(Debug)]
pub struct RangeHasher {
    size: u64,
    mtime_ns: i64,
    /// Blocks being filled: their bytes and the spans of them seen (sorted, disjoint).
    open: std::collections::BTreeMap<u64, OpenBlock>,
    /// Chaining values of the blocks complete (the whole file's hash when it is one block).
    done: std::collections::BTreeMap<u64, [u8; 32]>,
}

impl RangeHasher {
    /// A file of `size` bytes, modified at `mtime_ns`.
    pub fn new(size: u64, mtime_ns: i64) -> Self {
        Self { size, mtime_ns, open: Default::default(), done: Default::default() }
    }

    fn block_len(&self, k: u64) -> usize {
        (self.size - k * BLOCK).min(BLOCK) as usize
    }

    /// Adds the bytes `data` read at `offset`.
    pub fn add(&mut self, offset: u64, data: &[u8]) {
        let end = (offset + data.len() as u64).min(self.size);
        let mut at = offset;
        while at < end {
            let k = at / BLOCK;
            let (from, to) = ((at - k * BLOCK) as usize, (end.min((k + 1) * BLOCK) - k * BLOCK) as usize);
            let bytes = &data[(at - offset) as usize..(at - offset) as usize + (to - from)];
            at = k * BLOCK + to as u64;
            if self.done.contains_key(&k) {
                continue;
            }
            let len = self.block_len(k);
            let (buf, seen) = self.open.entry(k).or_insert_with(|| (vec![0; len], Vec::new()));
            buf[from..to].copy_from_slice(bytes);
            add_span(seen, (from, to));
            if seen.as_slice() == [(0, len)] {
                let (buf, _) = self.open.remove(&k).expect("open");
                let cv = self.chaining_value(k, &buf);
                self.done.insert(k, cv);
            }
        }
    }

    fn chaining_value(&self, k: u64, bytes: &[u8]) -> [u8; 32] {
        use blake3::hazmat::HasherExt;
        if self.size <= BLOCK {
            return *blake3::hash(bytes).as_bytes();
        }
        let mut h = blake3::Hasher::new();
        h.set_input_offset(k * BLOCK);
        h.update(bytes);
        h.finalize_non_root()
    }

    /// The record: the bytes no reader asked for read from `path`, every block hashed, the
    /// blocks merged into the root.
    pub fn finish(mut self, path: &Path) -> std::io::Result<ReadRecord> {
        use std::os::unix::fs::FileExt;
        let blocks = self.size.div_ceil(BLOCK);
        let mut unread = 0;
        if (self.done.len() as u64) < blocks {
            let f = File::open(path)?;
            for k in 0..blocks {
                if self.done.contains_key(&k) {
                    continue;
                }
                let len = self.block_len(k);
                let (mut buf, seen) = self.open.remove(&k).unwrap_or_else(|| (vec![0; len], Vec::new()));
                let mut from = 0;
                for (a, b) in seen.iter().copied().chain([(len, len)]) {
                    if from < a {
                        f.read_exact_at(&mut buf[from..a], k * BLOCK + from as u64)?;
                        unread += (a - from) as u64;
                    }
                    from = b;
                }
                let cv = self.chaining_value(k, &buf);
                self.done.insert(k, cv);
            }
        }
        let hash = if self.size == 0 {
            blake3::hash(b"")
        } else if self.size <= BLOCK {
            blake3::Hash::from_bytes(self.done[&0])
        } else {
            let left = blake3::hazmat::left_subtree_len(self.size);
            blake3::hazmat::merge_subtrees_root(
                &self.subtree(0, left),
                &self.subtree(left, self.size),
                blake3::hazmat::Mode::Hash,
            )
        };
        Ok(ReadRecord { bytes: self.size, blake3: hash.to_hex().to_string(), mtime_ns: self.mtime_ns, unread })
    }

    /// The chaining value of the subtree of bytes `[a, b)`, as BLAKE3 splits its tree: a left
    /// subtree of the largest power of two of chunks below the whole, which for more than a
    /// block is a whole number of blocks.
    fn subtree(&self, a: u64, b: u64) -> [u8; 32] {
        if b - a <= BLOCK {
            return self.done[&(a / BLOCK)];
        }
        let left = blake3::hazmat::left_subtree_len(b - a);
        blake3::hazmat::merge_subtrees_non_root(
            &self.subtree(a, a + left),
            &self.subtree(a + left, b),
            blake3::hazmat::Mode::Hash,
        )
    }
}

/// Adds the span `s` to the sorted, disjoint spans `seen`, merging what touches it.
fn add_span(seen: &mut Vec<(usize, usize)>, s: (usize, usize)) {
    let (mut a, mut b) = s;
    seen.retain(|&(x, y)| {
        if y < a || x > b {
            return true;
        }
        a = a.min(x);
        b = b.max(y);
        false
    });
    let at = seen.partition_point(|&(x, _)| x < a);
    seen.insert(at, (a, b));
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
        let mtime_ns = mtime_ns(&file.metadata()?);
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
                unread: 0,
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
    fn a_file_read_in_ranges_in_any_order_hashes_as_the_file_read_whole() {
        let tmp = tempfile::tempdir().unwrap();
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let sizes = [0u64, 1, 1024, 1025, BLOCK - 1, BLOCK, BLOCK + 1, 3 * BLOCK + 12_345, 5 * BLOCK];
        for size in sizes {
            let data: Vec<u8> = (0..size).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
            let path = tmp.path().join(format!("f{size}"));
            fs::write(&path, &data).unwrap();
            // The end first (an index), then the data in uneven reads, some twice, a gap left.
            let mut h = RangeHasher::new(size, 7);
            let tail = size.saturating_sub(5000);
            h.add(tail, &data[tail as usize..]);
            let mut at = 0u64;
            while at < tail {
                let n = (next() % 300_000 + 1).min(tail - at);
                if next() % 10 != 0 {
                    h.add(at, &data[at as usize..(at + n) as usize]);
                }
                if next() % 4 == 0 {
                    let back = at.saturating_sub(next() % 50_000);
                    h.add(back, &data[back as usize..(at + n) as usize]);
                }
                at += n;
            }
            let r = h.finish(&path).unwrap();
            assert_eq!((r.bytes, r.mtime_ns), (size, 7));
            assert_eq!(r.blake3, blake3::hash(&data).to_hex().to_string(), "size {size}");
        }
        // Bytes past the size at open are not the file's: a grown file is recorded as it was.
        let path = tmp.path().join("grown");
        fs::write(&path, vec![1u8; 3000]).unwrap();
        let mut h = RangeHasher::new(2000, 0);
        h.add(0, &[1u8; 3000]);
        assert_eq!(h.finish(&path).unwrap().blake3, blake3::hash(&[1u8; 2000]).to_hex().to_string());
    }

    #[test]
    fn staging_folders_have_one_level_per_export() {
        let out = Path::new("/o");
        assert_eq!(staging_dir(out, Path::new("/o/lerobot")), Path::new("/o/_staging/lerobot"));
        assert_eq!(staging_dir(out, Path::new("/o/ds/lr")), Path::new("/o/_staging/ds%2Flr"));
    }
}
