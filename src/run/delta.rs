//! Delta Lake tables (`output.format: delta`), in object storage or a local folder, written by
//! the Delta protocol's own rules, so that the readers that know Delta (delta-rs and its Python
//! package, polars, Spark, DuckDB's extension) read them. An object store cannot rename, so a
//! drive is committed the way Delta commits anything:
//!
//! - Its Parquet files are uploaded under names no other commit uses
//!   (`[split=S/]drive=X/part-<commit>-NNNNN.parquet`); until the log names them, no reader sees
//!   them.
//! - One log entry, `_delta_log/<version>.json`, then adds the drive's new files and removes its
//!   old ones (each file is tagged with its drive, [`DRIVE_TAG`]), created only if no other
//!   writer took that version first (`PutMode::Create`: `If-None-Match: *` on S3). A writer
//!   that loses the race reads the entries it missed and tries the next version. So a reader
//!   sees a drive's old files or its new ones, never a mix and never half of it, whatever
//!   process commits it and whenever a writer is killed; files of a commit that never happened
//!   are named by no version.
//! - A table is written by dashflow's tables' types made Delta's: unsigned integers widened to
//!   the next signed type, fixed-size binaries and lists as plain ones, timestamps in
//!   microseconds (Delta's unit) in UTC ([`conform_schema`]).
//!
//! Replaced files stay in the table's folder, as Delta keeps them for readers of older
//! versions, until a `VACUUM` (delta-rs: `DeltaTable.vacuum`) removes them.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex, OnceLock};

use arrow::array::ArrayRef;
use arrow::datatypes::{DataType, Field, Schema, SchemaRef, TimeUnit};
use arrow::record_batch::RecordBatch;
use object_store::path::Path as Key;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload};
use serde_json::{Value, json};

/// The tag of each file a commit adds: the drive whose rows it holds.
pub const DRIVE_TAG: &str = "dashflow.drive";

/// How many versions a commit tries before it gives up (each lost race reads the entries it
/// missed first).
const COMMIT_TRIES: usize = 1000;

/// Files up to this size are uploaded in one request; larger ones in parts of this size (S3's
/// parts are 5 MiB at least).
const PART_BYTES: usize = 8 << 20;

/// A Delta problem: the table and what went wrong.
#[derive(Debug, thiserror::Error)]
#[error("Delta table {table}: {message}")]
pub struct DeltaError {
    /// The table's location.
    pub table: String,
    /// What went wrong.
    pub message: String,
}

/// A table: its store and root, and what this process knows of its log.
pub struct Table {
    store: Arc<dyn ObjectStore>,
    root: Key,
    location: String,
    log: Mutex<Snapshot>,
}

impl std::fmt::Debug for Table {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Table").field("location", &self.location).finish()
    }
}

/// The state of a table's log up to a version.
#[derive(Debug, Default)]
struct Snapshot {
    /// The last version read; `None` before the table exists.
    version: Option<u64>,
    /// Its `metaData` action.
    metadata: Option<Value>,
    /// The files in the table, by path, with their `add` actions.
    active: BTreeMap<String, Value>,
    /// Whether the log's folder was checked for a log this module cannot read.
    checked: bool,
    /// The `dashflow.commit` of the last entry read, and its version.
    last_commit: Option<(String, u64)>,
}

impl Snapshot {
    fn apply(&mut self, version: u64, text: &str) -> Result<(), String> {
        for (n, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let action: Value =
                serde_json::from_str(line).map_err(|e| format!("version {version}, line {}: {e}", n + 1))?;
            if let Some(tag) = action.pointer("/commitInfo/dashflow.commit").and_then(Value::as_str) {
                self.last_commit = Some((tag.to_string(), version));
            } else if let Some(m) = action.get("metaData") {
                self.metadata = Some(m.clone());
            } else if let Some(path) = action.pointer("/add/path").and_then(Value::as_str) {
                self.active.insert(path.to_string(), action["add"].clone());
            } else if let Some(path) = action.pointer("/remove/path").and_then(Value::as_str) {
                self.active.remove(path);
            }
        }
        self.version = Some(version);
        Ok(())
    }

    /// The files of `drive`, by path, with their sizes.
    fn files_of(&self, drive: &str) -> Vec<(String, u64)> {
        self.active
            .iter()
            .filter(|(_, a)| a.get("tags").and_then(|t| t.get(DRIVE_TAG)).and_then(Value::as_str) == Some(drive))
            .map(|(p, a)| (p.clone(), a["size"].as_u64().unwrap_or(0)))
            .collect()
    }
}

/// A file of a table's last version: its path below the table's root, and its partition values.
pub type ActiveFile = (String, BTreeMap<String, String>);

/// A file a commit adds.
#[derive(Debug, Clone)]
pub struct AddFile {
    /// Its path below the table's root (not yet percent-encoded).
    pub path: String,
    /// The partition columns' values.
    pub partition_values: BTreeMap<String, String>,
    /// Its size.
    pub bytes: u64,
    /// Its rows.
    pub rows: u64,
}

/// What a commit of a drive put in a table, for the drive's manifest entry.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Committed {
    /// The table's location.
    pub table: String,
    /// The table's name and the drive's partition (`frames/split=train/drive=X`).
    pub partition: String,
    /// The files added, with their sizes.
    pub files: Vec<(String, u64)>,
}

/// The table at `location`: a URL (`s3://bucket/prefix/frames`) or an absolute folder. One per
/// location in a process, so that its workers share what they know of the log.
pub fn open(location: &str) -> Result<Arc<Table>, DeltaError> {
    static TABLES: OnceLock<Mutex<BTreeMap<String, Arc<Table>>>> = OnceLock::new();
    let mut tables = TABLES.get_or_init(Default::default).lock().expect("tables");
    if let Some(t) = tables.get(location) {
        return Ok(t.clone());
    }
    let err = |message: String| DeltaError { table: location.to_string(), message };
    let (store, root): (Arc<dyn ObjectStore>, Key) = if super::store::is_url(Path::new(location)) {
        let (store, root) = super::store::client(location).map_err(|e| err(e.message))?;
        (store, root)
    } else {
        let abs = std::path::absolute(location).map_err(|e| err(e.to_string()))?;
        let root = Key::from_absolute_path(&abs).map_err(|e| err(e.to_string()))?;
        (Arc::new(object_store::local::LocalFileSystem::new()), root)
    };
    let table = Arc::new(Table { store, root, location: location.to_string(), log: Mutex::default() });
    tables.insert(location.to_string(), table.clone());
    Ok(table)
}

impl Table {
    /// Its location, as given.
    pub fn location(&self) -> &str {
        &self.location
    }

    fn err(&self, message: impl std::fmt::Display) -> DeltaError {
        DeltaError { table: self.location.clone(), message: message.to_string() }
    }

    fn key(&self, rel: &str) -> Key {
        rel.split('/').fold(self.root.clone(), |k, part| k.join(part))
    }

    fn log_key(&self, version: u64) -> Key {
        self.key(&log_name(version))
    }

    /// Reads the log's entries after the last one read.
    fn refresh(&self, snap: &mut Snapshot) -> Result<(), DeltaError> {
        if !snap.checked {
            self.first_read(snap)?;
        }
        loop {
            let next = snap.version.map_or(0, |v| v + 1);
            let Some(text) = self.read_entry(next)? else { return Ok(()) };
            snap.apply(next, &text).map_err(|e| self.err(e))?;
        }
    }

    /// The entry of `version`, if it is written.
    fn read_entry(&self, version: u64) -> Result<Option<String>, DeltaError> {
        self.read_file(&log_name(version))
    }

    /// The first read of the log: every entry listed, fetched 16 at once (a table of a large
    /// fleet has an entry per drive), applied in order.
    fn first_read(&self, snap: &mut Snapshot) -> Result<(), DeltaError> {
        use futures::{StreamExt, TryStreamExt};
        let log = self.key("_delta_log");
        let names: Vec<String> = super::store::block_on(async {
            self.store.list(Some(&log)).map_ok(|m| m.location.filename().unwrap_or("").to_string()).try_collect().await
        })
        .map_err(|e| self.err(e))?;
        let mut versions: Vec<u64> = names.iter().filter_map(|n| n.strip_suffix(".json")?.parse().ok()).collect();
        versions.sort();
        // A table whose first entries are gone (cleaned after a checkpoint) is read from its
        // checkpoint, which this module does not read: refuse it rather than miss files.
        if !names.is_empty() && versions.first() != Some(&0) {
            return Err(self.err(
                "its log starts at a checkpoint (its first entries were cleaned up), which dashflow does not read; write a new table",
            ));
        }
        // Up to the first gap: what follows it is read one by one.
        let upto = versions.iter().enumerate().take_while(|(i, v)| *i as u64 == **v).count();
        let texts: Vec<Option<String>> = super::store::block_on(async {
            let reads = versions[..upto].iter().map(|v| {
                let key = self.log_key(*v);
                async move { read_key(&*self.store, &key).await }
            });
            futures::stream::iter(reads).buffered(16).try_collect().await
        })
        .map_err(|e| self.err(e))?;
        for (v, text) in versions[..upto].iter().zip(texts) {
            let text = text.ok_or_else(|| self.err(format!("version {v} was listed, then could not be read")))?;
            snap.apply(*v, &text).map_err(|e| self.err(e))?;
        }
        snap.checked = true;
        Ok(())
    }

    /// The files of `drive` in the table now, with their sizes (what a manifest entry records).
    pub fn files_of(&self, drive: &str) -> Result<Vec<(String, u64)>, DeltaError> {
        let mut snap = self.log.lock().expect("log");
        self.refresh(&mut snap)?;
        Ok(snap.files_of(drive))
    }

    /// Puts the table's files, as its last version names them, into `dir` laid out as a
    /// Hive-partitioned folder (`[split=S/]drive=X/<file>`, the values as
    /// `run::drive::partition_value` writes them), for what reads such folders (the reports,
    /// `describe`): hard links for a table in a local folder, copies of the objects for one in
    /// object storage. Returns the files put.
    pub fn materialize(&self, dir: &Path) -> Result<usize, DeltaError> {
        let (active, columns) = self.active()?;
        let local = !super::store::is_url(Path::new(&self.location));
        for (path, values) in &active {
            let mut dest = dir.to_path_buf();
            for c in &columns {
                let v = values.get(c).map_or("", String::as_str);
                dest.push(format!("{c}={}", super::drive::partition_value(v)));
            }
            dest.push(Path::new(&path).file_name().unwrap_or_default());
            let ioe = |e: std::io::Error| self.err(format!("{}: {e}", dest.display()));
            std::fs::create_dir_all(dest.parent().expect("a parent")).map_err(ioe)?;
            if local {
                let src = Path::new(&self.location).join(path);
                std::fs::hard_link(&src, &dest).or_else(|_| std::fs::copy(&src, &dest).map(|_| ())).map_err(ioe)?;
            } else {
                let key = self.key(path);
                let bytes = super::store::block_on(async { self.store.get(&key).await?.bytes().await })
                    .map_err(|e| self.err(format!("{key}: {e}")))?;
                std::fs::write(&dest, &bytes).map_err(ioe)?;
            }
        }
        Ok(active.len())
    }

    /// The files of the table's last version: each file's path below the table's root (as a
    /// path of the store), with its partition values; and the partition columns.
    pub fn active(&self) -> Result<(Vec<ActiveFile>, Vec<String>), DeltaError> {
        let mut snap = self.log.lock().expect("log");
        self.refresh(&mut snap)?;
        let files = snap
            .active
            .values()
            .map(|add| {
                let values =
                    add.get("partitionValues").and_then(|v| serde_json::from_value(v.clone()).ok()).unwrap_or_default();
                (decode_path(add["path"].as_str().unwrap_or("")), values)
            })
            .collect();
        let columns = snap
            .metadata
            .as_ref()
            .and_then(|m| serde_json::from_value(m["partitionColumns"].clone()).ok())
            .unwrap_or_default();
        Ok((files, columns))
    }

    /// The text of the file `rel` below the table's root (a report, `_dataset.json`), if there
    /// is one.
    pub fn read_file(&self, rel: &str) -> Result<Option<String>, DeltaError> {
        let key = self.key(rel);
        super::store::block_on(read_key(&*self.store, &key)).map_err(|e| self.err(format!("{key}: {e}")))
    }

    /// Writes the file `rel` below the table's root (one request: whole or not at all).
    pub fn put_file(&self, rel: &str, text: String) -> Result<(), DeltaError> {
        let key = self.key(rel);
        super::store::block_on(self.store.put(&key, PutPayload::from(text.into_bytes())))
            .map(|_| ())
            .map_err(|e| self.err(format!("{key}: {e}")))
    }

    /// Uploads the local file `local` to `rel` below the table's root; returns its size.
    pub fn upload(&self, local: &Path, rel: &str) -> Result<u64, DeltaError> {
        use std::io::Read;
        let key = self.key(rel);
        let ioe = |e: std::io::Error| self.err(format!("{}: {e}", local.display()));
        let mut file = std::fs::File::open(local).map_err(ioe)?;
        let size = file.metadata().map_err(ioe)?.len();
        if size as usize <= PART_BYTES {
            let mut bytes = Vec::with_capacity(size as usize);
            file.read_to_end(&mut bytes).map_err(ioe)?;
            super::store::block_on(self.store.put(&key, PutPayload::from(bytes)))
                .map_err(|e| self.err(format!("{key}: {e}")))?;
            return Ok(size);
        }
        // The parts are sent from the runtime (up to 4 at once) while the next is read; an
        // upload that fails is aborted, so that the store keeps none of its parts.
        super::store::block_on(async {
            let upload = self.store.put_multipart(&key).await.map_err(|e| self.err(format!("{key}: {e}")))?;
            let mut parts = object_store::WriteMultipart::new_with_chunk_size(upload, PART_BYTES);
            let mut buf = vec![0u8; PART_BYTES];
            let sent: Result<(), DeltaError> = async {
                loop {
                    let n = file.read(&mut buf).map_err(ioe)?;
                    if n == 0 {
                        return Ok(());
                    }
                    parts.wait_for_capacity(4).await.map_err(|e| self.err(format!("{key}: {e}")))?;
                    parts.write(&buf[..n]);
                }
            }
            .await;
            match sent {
                Ok(()) => parts.finish().await.map(|_| ()).map_err(|e| self.err(format!("{key}: {e}"))),
                Err(e) => {
                    let _ = parts.abort().await;
                    Err(e)
                }
            }
        })?;
        Ok(size)
    }

    /// Commits `drive`: its files in the table become `adds` (uploaded already), in one log
    /// entry that also removes the files it had. `schema` is the rows' schema (already
    /// [`conform_schema`]d), `partition_columns` the columns kept in folder names. Returns the
    /// version written, or `None` where there was nothing to change.
    pub fn commit_drive(
        &self,
        drive: &str,
        adds: &[AddFile],
        schema: Option<&Schema>,
        partition_columns: &[String],
    ) -> Result<Option<u64>, DeltaError> {
        let (now, tag) = (now_ms(), commit_tag());
        let mut snap = self.log.lock().expect("log");
        for _ in 0..COMMIT_TRIES {
            self.refresh(&mut snap)?;
            // A request that wrote the entry but whose answer was lost, retried, finds the
            // version taken: by this very commit.
            if let Some((t, version)) = &snap.last_commit
                && *t == tag
            {
                return Ok(Some(*version));
            }
            let old = snap.files_of(drive);
            if adds.is_empty() && old.is_empty() {
                return Ok(None);
            }
            let mut actions = vec![json!({"commitInfo": {
                "timestamp": now,
                "operation": "WRITE",
                "operationParameters": {"mode": "Overwrite", "drive": drive},
                "engineInfo": format!("dashflow {}", env!("CARGO_PKG_VERSION")),
                "dashflow.writer": writer(),
                "dashflow.commit": tag,
                "isBlindAppend": false,
            }})];
            if let Some(meta) = self.metadata_change(&snap, drive, schema, partition_columns)? {
                if snap.version.is_none() {
                    actions.push(json!({"protocol": {"minReaderVersion": 1, "minWriterVersion": 2}}));
                }
                actions.push(json!({ "metaData": meta }));
            }
            for (path, size) in &old {
                actions.push(json!({"remove": {
                    "path": path, "deletionTimestamp": now, "dataChange": true,
                    "extendedFileMetadata": true, "size": size,
                    "partitionValues": snap.active[path].get("partitionValues").cloned().unwrap_or(json!({})),
                }}));
            }
            for a in adds {
                actions.push(json!({"add": {
                    "path": encode_path(&a.path),
                    "partitionValues": a.partition_values,
                    "size": a.bytes,
                    "modificationTime": now,
                    "dataChange": true,
                    "stats": json!({"numRecords": a.rows}).to_string(),
                    "tags": { DRIVE_TAG: drive },
                }}));
            }
            let body: String = actions.iter().map(|a| a.to_string() + "\n").collect();
            let version = snap.version.map_or(0, |v| v + 1);
            let key = self.log_key(version);
            let opts = PutOptions { mode: PutMode::Create, ..Default::default() };
            match super::store::block_on(self.store.put_opts(&key, PutPayload::from(body.clone().into_bytes()), opts)) {
                Ok(_) => {
                    snap.apply(version, &body).map_err(|e| self.err(e))?;
                    tracing::debug!(table = %self.location, drive, version, "committed");
                    return Ok(Some(version));
                }
                // Another writer took this version: read it, and try the next.
                Err(object_store::Error::AlreadyExists { .. }) | Err(object_store::Error::Precondition { .. }) => {
                    tracing::debug!(table = %self.location, drive, version, "version taken by another writer");
                }
                Err(e) => return Err(self.err(format!("{key}: {e}"))),
            }
        }
        Err(self.err(format!("{COMMIT_TRIES} versions were taken by other writers while drive {drive} was committed")))
    }

    /// The `metaData` action a commit writes: the table's first, or a new schema where the
    /// drive's rows have another and no other drive has files in the table; `None` where the
    /// table's stays. Another schema beside other drives' files is refused.
    fn metadata_change(
        &self,
        snap: &Snapshot,
        drive: &str,
        schema: Option<&Schema>,
        partition_columns: &[String],
    ) -> Result<Option<Value>, DeltaError> {
        let Some(schema) = schema else { return Ok(None) };
        // The partition columns are in the table's schema, not in its files (their values are
        // in the log), at the end as a Hive dataset reads them.
        let mut fields: Vec<Field> = schema.fields().iter().map(|f| f.as_ref().clone()).collect();
        for c in partition_columns {
            if schema.field_with_name(c).is_err() {
                fields.push(Field::new(c, DataType::Utf8, true));
            }
        }
        let schema_value = delta_schema(&Schema::new(fields)).map_err(|e| self.err(e))?;
        let schema_string = schema_value.to_string();
        if let Some(m) = &snap.metadata {
            let same_schema = m["schemaString"]
                .as_str()
                .and_then(|s| serde_json::from_str::<Value>(s).ok())
                .is_some_and(|s| s == schema_value);
            let same_parts = m["partitionColumns"] == json!(partition_columns);
            if same_schema && same_parts {
                return Ok(None);
            }
            let others = snap.files_of(drive).len();
            let others = snap.active.len() - others;
            if others > 0 {
                return Err(self.err(format!(
                    "drive {drive}'s rows have another schema or partitioning than the table's, which holds {others} files of other drives; write to a new table, or remove this one to rewrite it"
                )));
            }
        }
        let id = snap.metadata.as_ref().and_then(|m| m.get("id").cloned()).unwrap_or_else(|| json!(new_id()));
        Ok(Some(json!({
            "id": id,
            "format": {"provider": "parquet", "options": {}},
            "schemaString": schema_string,
            "partitionColumns": partition_columns,
            "configuration": {},
            "createdTime": now_ms(),
        })))
    }
}

/// Who writes a commit: the host and the process (`commitInfo`'s `dashflow.writer`).
fn writer() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    format!("{}/{}", host.trim(), std::process::id())
}

/// The log entry of `version`, below a table's root.
fn log_name(version: u64) -> String {
    format!("_delta_log/{version:020}.json")
}

/// A whole object as text, `None` if there is none.
async fn read_key(store: &dyn ObjectStore, key: &Key) -> Result<Option<String>, object_store::Error> {
    match store.get(key).await {
        Ok(r) => Ok(Some(String::from_utf8_lossy(&r.bytes().await?).into_owned())),
        Err(object_store::Error::NotFound { .. }) => Ok(None),
        Err(e) => Err(e),
    }
}

fn now_ms() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as i64)
}

/// A random id: 16 bytes from the system's hasher seeds, the time and the process.
fn random_bytes() -> [u8; 16] {
    use std::hash::{BuildHasher, Hasher};
    let mut out = [0u8; 16];
    for (i, chunk) in out.chunks_mut(8).enumerate() {
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_u128(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos()));
        h.write_u32(std::process::id());
        h.write_usize(i);
        chunk.copy_from_slice(&h.finish().to_le_bytes());
    }
    out
}

/// A new table id, in the UUID form Delta readers expect.
fn new_id() -> String {
    let b = random_bytes();
    let hex: String = b.iter().map(|x| format!("{x:02x}")).collect();
    format!("{}-{}-{}-{}-{}", &hex[..8], &hex[8..12], &hex[12..16], &hex[16..20], &hex[20..])
}

/// A name for one commit's files, that no other commit uses.
pub fn commit_tag() -> String {
    random_bytes()[..8].iter().map(|x| format!("{x:02x}")).collect()
}

/// A path as the log names it: a relative URI (every byte but unreserved ones, `/` and `=`
/// percent-encoded).
fn encode_path(path: &str) -> String {
    let mut out = String::with_capacity(path.len());
    for b in path.bytes() {
        if b.is_ascii_alphanumeric() || b"-._~/=".contains(&b) {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

/// A path of the log as a path of the store (`%XX` decoded).
fn decode_path(path: &str) -> String {
    let b = path.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = |k: usize| b.get(k).and_then(|c| (*c as char).to_digit(16));
        match (b[i], hex(i + 1), hex(i + 2)) {
            (b'%', Some(h), Some(l)) => {
                out.push((h * 16 + l) as u8);
                i += 3;
            }
            (c, _, _) => {
                out.push(c);
                i += 1;
            }
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// The type a column of `t` is written as in a Delta table.
fn conform_type(t: &DataType) -> Result<DataType, String> {
    use DataType as D;
    let list = |f: &Field| -> Result<DataType, String> {
        Ok(D::List(Arc::new(Field::new("element", conform_type(f.data_type())?, f.is_nullable()))))
    };
    Ok(match t {
        D::Utf8 | D::LargeUtf8 | D::Utf8View => D::Utf8,
        D::Binary | D::LargeBinary | D::BinaryView | D::FixedSizeBinary(_) => D::Binary,
        D::Boolean | D::Int8 | D::Int16 | D::Int32 | D::Int64 | D::Float32 | D::Float64 | D::Date32 => t.clone(),
        D::Float16 => D::Float32,
        D::UInt8 => D::Int16,
        D::UInt16 => D::Int32,
        D::UInt32 | D::UInt64 => D::Int64,
        D::Timestamp(_, _) => D::Timestamp(TimeUnit::Microsecond, Some("UTC".into())),
        D::List(f) | D::LargeList(f) | D::FixedSizeList(f, _) => list(f)?,
        D::Dictionary(_, v) => conform_type(v)?,
        D::Struct(fields) => D::Struct(
            fields
                .iter()
                .map(|f| Ok(Field::new(f.name(), conform_type(f.data_type())?, f.is_nullable())))
                .collect::<Result<Vec<_>, String>>()?
                .into(),
        ),
        other => return Err(format!("a column of type {other} has no Delta type")),
    })
}

/// `schema` with the types a Delta table holds (see the module's notes); its metadata stays.
pub fn conform_schema(schema: &Schema) -> Result<SchemaRef, String> {
    let fields = schema
        .fields()
        .iter()
        .map(|f| {
            let t = conform_type(f.data_type()).map_err(|e| format!("column `{}`: {e}", f.name()))?;
            Ok(Field::new(f.name(), t, f.is_nullable()).with_metadata(f.metadata().clone()))
        })
        .collect::<Result<Vec<_>, String>>()?;
    Ok(Arc::new(Schema::new_with_metadata(fields, schema.metadata().clone())))
}

/// `batch` cast to `schema` (its [`conform_schema`]); a value that does not fit (an unsigned
/// 64-bit integer above the signed range) is an error, never a null.
pub fn conform_batch(batch: &RecordBatch, schema: &SchemaRef) -> Result<RecordBatch, arrow::error::ArrowError> {
    let opts = arrow::compute::CastOptions { safe: false, ..Default::default() };
    let cols = batch
        .columns()
        .iter()
        .zip(schema.fields())
        .map(|(c, f)| {
            if c.data_type() == f.data_type() {
                Ok(c.clone())
            } else {
                arrow::compute::cast_with_options(c, f.data_type(), &opts)
            }
        })
        .collect::<Result<Vec<ArrayRef>, _>>()?;
    RecordBatch::try_new(schema.clone(), cols)
}

/// The Delta name of a (conformed) type.
fn delta_type(t: &DataType) -> Result<Value, String> {
    use DataType as D;
    Ok(match t {
        D::Utf8 => json!("string"),
        D::Binary => json!("binary"),
        D::Boolean => json!("boolean"),
        D::Int8 => json!("byte"),
        D::Int16 => json!("short"),
        D::Int32 => json!("integer"),
        D::Int64 => json!("long"),
        D::Float32 => json!("float"),
        D::Float64 => json!("double"),
        D::Date32 => json!("date"),
        D::Timestamp(TimeUnit::Microsecond, Some(_)) => json!("timestamp"),
        D::List(f) => {
            json!({"type": "array", "elementType": delta_type(f.data_type())?, "containsNull": f.is_nullable()})
        }
        D::Struct(fields) => {
            json!({"type": "struct", "fields": fields.iter().map(|f| delta_field(f)).collect::<Result<Vec<_>, _>>()?})
        }
        other => return Err(format!("type {other} has no Delta name (conform the schema first)")),
    })
}

fn delta_field(f: &Field) -> Result<Value, String> {
    Ok(json!({"name": f.name(), "type": delta_type(f.data_type())?, "nullable": f.is_nullable(), "metadata": {}}))
}

/// A table's Delta schema (`schemaString`), from its conformed Arrow schema.
fn delta_schema(schema: &Schema) -> Result<Value, String> {
    let fields = schema.fields().iter().map(|f| delta_field(f)).collect::<Result<Vec<_>, _>>()?;
    Ok(json!({"type": "struct", "fields": fields}))
}

fn committed() -> &'static Mutex<BTreeMap<String, Vec<Committed>>> {
    static COMMITTED: OnceLock<Mutex<BTreeMap<String, Vec<Committed>>>> = OnceLock::new();
    COMMITTED.get_or_init(Default::default)
}

/// Records what a commit of `drive` put in a table, for its manifest entry.
pub fn record(drive: &str, c: Committed) {
    committed().lock().expect("committed").entry(drive.to_string()).or_default().push(c);
}

/// What this process committed of `drive` since it was last asked, taken out.
pub fn take_committed(drive: &str) -> Vec<Committed> {
    committed().lock().expect("committed").remove(drive).unwrap_or_default()
}

/// Forgets what was recorded of `drive` (it failed, or starts again).
pub fn forget(drive: &str) {
    committed().lock().expect("committed").remove(drive);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(dir: &Path) -> Arc<Table> {
        open(dir.to_str().unwrap()).unwrap()
    }

    fn add(path: &str) -> AddFile {
        AddFile { path: path.into(), partition_values: BTreeMap::new(), bytes: 3, rows: 1 }
    }

    #[test]
    fn a_drive_recommitted_replaces_its_files_and_leaves_the_others() {
        let tmp = tempfile::tempdir().unwrap();
        let t = table(&tmp.path().join("t"));
        let schema = Schema::new(vec![Field::new("x", DataType::Int64, false)]);
        assert_eq!(t.commit_drive("a", &[add("drive=a/p1.parquet")], Some(&schema), &[]).unwrap(), Some(0));
        assert_eq!(t.commit_drive("b", &[add("drive=b/p1.parquet")], Some(&schema), &[]).unwrap(), Some(1));
        assert_eq!(t.commit_drive("a", &[add("drive=a/p2.parquet")], Some(&schema), &[]).unwrap(), Some(2));
        assert_eq!(t.files_of("a").unwrap(), vec![("drive=a/p2.parquet".to_string(), 3)]);
        assert_eq!(t.files_of("b").unwrap().len(), 1);
        // A second writer (another process's view of the table) reads every entry, and takes
        // the next version.
        let other =
            Table { store: t.store.clone(), root: t.root.clone(), location: "other".into(), log: Mutex::default() };
        assert_eq!(other.commit_drive("b", &[], None, &[]).unwrap(), Some(3));
        assert!(other.files_of("b").unwrap().is_empty());
        // The first one learns of it when it commits next.
        assert_eq!(t.commit_drive("a", &[add("drive=a/p3.parquet")], None, &[]).unwrap(), Some(4));
        assert!(t.files_of("b").unwrap().is_empty());
        // Nothing to remove and nothing to add: no version.
        assert_eq!(t.commit_drive("c", &[], None, &[]).unwrap(), None);
        let first = std::fs::read_to_string(tmp.path().join("t/_delta_log/00000000000000000000.json")).unwrap();
        assert!(first.contains("\"protocol\"") && first.contains("\"metaData\""), "{first}");
    }

    #[test]
    fn another_schema_beside_other_drives_is_refused_and_types_are_made_deltas() {
        let tmp = tempfile::tempdir().unwrap();
        let t = table(&tmp.path().join("t"));
        let one = conform_schema(&Schema::new(vec![Field::new("n", DataType::UInt32, false)])).unwrap();
        assert_eq!(one.field(0).data_type(), &DataType::Int64);
        t.commit_drive("a", &[add("a.parquet")], Some(&one), &[]).unwrap();
        let two = Schema::new(vec![Field::new("m", DataType::Int64, false)]);
        let e = t.commit_drive("b", &[add("b.parquet")], Some(&two), &[]).unwrap_err();
        assert!(e.to_string().contains("another schema"), "{e}");
        // The only drive may change it.
        assert!(t.commit_drive("a", &[add("a2.parquet")], Some(&two), &[]).is_ok());
        let ts = DataType::Timestamp(TimeUnit::Nanosecond, Some("UTC".into()));
        assert_eq!(delta_type(&conform_type(&ts).unwrap()).unwrap(), json!("timestamp"));
        let l = DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, false)), 3);
        assert_eq!(delta_type(&conform_type(&l).unwrap()).unwrap()["elementType"], json!("float"));
        assert_eq!(encode_path("split=a b/drive=x%y/p.parquet"), "split=a%20b/drive=x%25y/p.parquet");
        assert_eq!(decode_path("split=a%20b/drive=x%25y/p.parquet"), "split=a b/drive=x%y/p.parquet");
    }

    #[test]
    fn writers_racing_for_versions_each_commit_every_drive_once() {
        let tmp = tempfile::tempdir().unwrap();
        let t = table(&tmp.path().join("t"));
        let schema = Schema::new(vec![Field::new("x", DataType::Int64, false)]);
        // Two processes' views of one table, each committing its drives as fast as it can.
        let views: Vec<Table> = (0..2)
            .map(|i| Table {
                store: t.store.clone(),
                root: t.root.clone(),
                location: format!("v{i}"),
                log: Mutex::default(),
            })
            .collect();
        std::thread::scope(|s| {
            for (i, v) in views.iter().enumerate() {
                let schema = &schema;
                s.spawn(move || {
                    for k in 0..20 {
                        let drive = format!("w{i}-{k}");
                        v.commit_drive(&drive, &[add(&format!("drive={drive}/a.parquet"))], Some(schema), &[]).unwrap();
                    }
                });
            }
        });
        // 40 versions, one per drive, none lost and none doubled.
        let log = tmp.path().join("t/_delta_log");
        assert_eq!(std::fs::read_dir(&log).unwrap().count(), 40);
        let fresh = table(&tmp.path().join("t"));
        for i in 0..2 {
            for k in 0..20 {
                assert_eq!(fresh.files_of(&format!("w{i}-{k}")).unwrap().len(), 1);
            }
        }
        let first = std::fs::read_to_string(log.join(format!("{:020}.json", 0))).unwrap();
        let second = std::fs::read_to_string(log.join(format!("{:020}.json", 1))).unwrap();
        assert!(first.contains("metaData") && !second.contains("metaData"), "{second}");
    }

    #[test]
    fn a_large_file_is_uploaded_in_parts_whole() {
        let tmp = tempfile::tempdir().unwrap();
        let t = table(&tmp.path().join("t"));
        let local = tmp.path().join("big");
        let bytes: Vec<u8> = (0..PART_BYTES * 2 + 12345).map(|i| (i % 251) as u8).collect();
        std::fs::write(&local, &bytes).unwrap();
        assert_eq!(t.upload(&local, "drive=a/big.parquet").unwrap(), bytes.len() as u64);
        assert!(std::fs::read(tmp.path().join("t/drive=a/big.parquet")).unwrap() == bytes);
    }

    #[test]
    fn a_value_that_does_not_fit_is_an_error_not_a_null() {
        let schema = Arc::new(Schema::new(vec![Field::new("n", DataType::UInt64, false)]));
        let b =
            RecordBatch::try_new(schema.clone(), vec![Arc::new(arrow::array::UInt64Array::from(vec![1, u64::MAX]))])
                .unwrap();
        assert!(conform_batch(&b, &conform_schema(&schema).unwrap()).is_err());
    }
}
