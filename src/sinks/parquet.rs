//! Hive-partitioned Parquet datasets (`OUT/<table>/drive=<id>/part-NNNNN.parquet`, zstd) whose
//! drives are committed atomically: a drive's files are written into a hidden temporary folder
//! and renamed into place only once the drive is complete, so readers see all of a drive's
//! files or none, and a rerun replaces a drive's old files in one step (`renameat2` with
//! `RENAME_EXCHANGE` on Linux), by the rules of [`crate::run::commit`].

use std::fs::{self, File};
use std::path::{Path, PathBuf};

use arrow::record_batch::RecordBatch;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;

use crate::domain::schema::TableKind;
use crate::run::drive::partition_value;

/// Errors while writing a dataset.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SinkError {
    /// File system failure.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A drive's rows do not give one value of the partition column.
    #[error("drive {drive}: {message}")]
    Partition {
        /// The drive.
        drive: String,
        /// What is wrong.
        message: String,
    },
    /// A Delta table could not take the drive.
    #[error(transparent)]
    Delta(#[from] crate::run::delta::DeltaError),
    /// Parquet encoding failure.
    #[error("{path}: {source}")]
    Parquet {
        /// The file.
        path: PathBuf,
        /// The error.
        source: parquet::errors::ParquetError,
    },
}

/// How files are laid out.
#[derive(Debug, Clone)]
pub struct Layout {
    /// Dataset root (the pipeline's `output`).
    pub root: PathBuf,
    /// Table name (folder under the root).
    pub table: String,
    /// Rows per file before a new part starts.
    pub max_rows_per_file: usize,
    /// Rows per row group.
    pub row_group_rows: usize,
    /// Bytes per row group (encoded, as the writer estimates them): the writer holds a row
    /// group in memory until it is flushed, so this bounds a sink's memory with large rows.
    pub row_group_bytes: usize,
    /// zstd level.
    pub zstd_level: i32,
    /// The table kind of the rows (names its contract in `schemas/`), stored in each file.
    pub kind: TableKind,
    /// A column whose (per-drive) value is a partition level above the drive
    /// (`split=train/drive=X`); it is not stored in the files, as Hive does.
    pub partition_by: Option<String>,
    /// The Delta table the drive is committed to (`output.format: delta`); `None`: the
    /// Hive-partitioned folder under the root. The files are written under the root first, in
    /// either case.
    pub delta: Option<std::sync::Arc<crate::run::delta::Table>>,
}

/// The files of one drive of one table, being written.
pub struct DriveWriter {
    layout: Layout,
    drive: String,
    tmp: PathBuf,
    writer: Option<ArrowWriter<File>>,
    part: usize,
    rows_in_file: usize,
    rows: u64,
    files: usize,
    /// The drive's value of the partition column, once its first row is seen.
    partition: Option<String>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SinkError + '_ {
    move |source| SinkError::Io { path: path.to_path_buf(), source }
}

impl DriveWriter {
    /// Starts the files of `drive`.
    pub fn new(layout: Layout, drive: &str) -> Self {
        let name = format!("drive={}", partition_value(drive));
        let tmp = match layout.delta {
            // Beside the tables' folders: a Delta table elsewhere leaves no folder here.
            Some(_) => crate::run::commit::tmp_path(&layout.root, &format!("{}.{name}", layout.table)),
            None => crate::run::commit::tmp_path(&layout.root.join(&layout.table), &name),
        };
        Self {
            layout,
            drive: drive.into(),
            tmp,
            writer: None,
            part: 0,
            rows_in_file: 0,
            rows: 0,
            files: 0,
            partition: None,
        }
    }

    /// The final folder of this drive.
    pub fn final_dir(&self) -> PathBuf {
        let mut dir = self.layout.root.join(&self.layout.table);
        if let (Some(col), Some(v)) = (&self.layout.partition_by, &self.partition) {
            dir = dir.join(format!("{col}={}", partition_value(v)));
        }
        dir.join(format!("drive={}", partition_value(&self.drive)))
    }

    /// The drive's folders under every value of the partition column but `keep`: a drive that
    /// moved to another split leaves none behind.
    fn other_partitions(&self, keep: Option<&Path>) -> Vec<PathBuf> {
        let Some(col) = &self.layout.partition_by else { return Vec::new() };
        let table = self.layout.root.join(&self.layout.table);
        let Ok(entries) = fs::read_dir(&table) else { return Vec::new() };
        let prefix = format!("{col}=");
        let name = format!("drive={}", partition_value(&self.drive));
        entries
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
            .map(|e| e.path().join(&name))
            .filter(|p| p.is_dir() && Some(p.as_path()) != keep)
            .collect()
    }

    /// Takes the partition column out of `batch`, checking the drive has one value of it.
    fn strip_partition(&mut self, batch: &RecordBatch) -> Result<RecordBatch, SinkError> {
        use arrow::array::{Array, AsArray};
        let Some(col) = &self.layout.partition_by else { return Ok(batch.clone()) };
        let bad = |m: String| SinkError::Partition { drive: self.drive.clone(), message: m };
        let Ok(i) = batch.schema().index_of(col) else { return Err(bad(format!("the rows have no column `{col}`"))) };
        let values =
            batch.column(i).as_string_opt::<i32>().ok_or_else(|| bad(format!("`{col}` is not a string column")))?;
        for k in 0..values.len() {
            let v = (!values.is_null(k)).then(|| values.value(k)).ok_or_else(|| bad(format!("`{col}` is null")))?;
            match &self.partition {
                None => self.partition = Some(v.to_string()),
                Some(p) if p != v => return Err(bad(format!("rows of one drive have `{col}` `{p}` and `{v}`"))),
                Some(_) => {}
            }
        }
        let mut b = batch.clone();
        b.remove_column(i);
        Ok(b)
    }

    /// Rows written so far.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    fn open(&mut self, batch: &RecordBatch) -> Result<(), SinkError> {
        if self.part == 0 {
            if self.tmp.exists() {
                fs::remove_dir_all(&self.tmp).map_err(io(&self.tmp))?;
            }
            fs::create_dir_all(&self.tmp).map_err(io(&self.tmp))?;
        }
        let path = self.tmp.join(format!("part-{:05}.parquet", self.part));
        let file = File::create(&path).map_err(io(&path))?;
        let w = ArrowWriter::try_new(file, batch.schema(), Some(self.props(&batch.schema())))
            .map_err(|source| SinkError::Parquet { path, source })?;
        self.writer = Some(w);
        self.part += 1;
        self.files += 1;
        self.rows_in_file = 0;
        Ok(())
    }

    fn props(&self, schema: &arrow::datatypes::Schema) -> WriterProperties {
        let mut b = WriterProperties::builder()
            .set_compression(Compression::ZSTD(ZstdLevel::try_new(self.layout.zstd_level).unwrap_or_default()))
            .set_max_row_group_row_count(Some(self.layout.row_group_rows))
            .set_max_row_group_bytes(Some(self.layout.row_group_bytes.max(1)))
            .set_key_value_metadata(Some(vec![
                KeyValue::new("dashflow.table".into(), self.layout.table.clone()),
                KeyValue::new("dashflow.kind".into(), self.layout.kind.name().to_string()),
                KeyValue::new("dashflow.drive".into(), self.drive.clone()),
            ]));
        // Pixels and image bytes repeat nothing a dictionary could use: dictionary encoding
        // them only costs hashing before falling back. They are most of a frames table's bytes,
        // and zstd's fastest level compresses them nearly as well as the default. Nor do they
        // get statistics: the minimum and maximum of a `fixed_size_binary` column cannot be
        // truncated, so every page's would be a whole frame, kept in memory for the file's page
        // index until the file closes (16 MiB over a 10-minute drive at 256 x 256) and written
        // into it, for values no reader filters on.
        for path in byte_columns(schema) {
            b = b.set_column_dictionary_enabled(path.clone(), false);
            b = b.set_column_statistics_enabled(path.clone(), EnabledStatistics::None);
            b = b.set_column_compression(
                path,
                Compression::ZSTD(ZstdLevel::try_new(BYTES_ZSTD_LEVEL).unwrap_or_default()),
            );
        }
        b.build()
    }

    /// Flags the rows of source files that ended in a fault: in a table with `source_file` and
    /// `file_fault` columns, rows whose `source_file` is a key of `faults` get its value (the
    /// reason code) in `file_fault`. Rows are written before a file's fault is known, so the
    /// drive's uncommitted part files that hold such rows are rewritten here, before commit,
    /// a few rows at a time (memory stays at a few rows, whatever the file's size).
    pub fn flag_faulted_files(&mut self, faults: &std::collections::HashMap<String, String>) -> Result<(), SinkError> {
        self.close_file()?;
        if faults.is_empty() || self.files == 0 {
            return Ok(());
        }
        for part in 0..self.part {
            let path = self.tmp.join(format!("part-{part:05}.parquet"));
            if part_has_faulted_rows(&path, faults)? {
                self.rewrite_flagged(&path, faults)?;
            }
        }
        Ok(())
    }

    fn rewrite_flagged(
        &self,
        path: &Path,
        faults: &std::collections::HashMap<String, String>,
    ) -> Result<(), SinkError> {
        use arrow::array::{Array, AsArray, StringArray};
        let pq = |source| SinkError::Parquet { path: path.to_path_buf(), source };
        let reader = ParquetRecordBatchReaderBuilder::try_new(File::open(path).map_err(io(path))?)
            .map_err(pq)?
            .with_batch_size(REWRITE_BATCH_ROWS);
        let schema = reader.schema().clone();
        let (Ok(src), Ok(flag)) = (schema.index_of("source_file"), schema.index_of("file_fault")) else {
            return Ok(());
        };
        let new_path = path.with_extension("parquet.flagged");
        let pqn = |source| SinkError::Parquet { path: new_path.clone(), source };
        let file = File::create(&new_path).map_err(io(&new_path))?;
        let mut w = ArrowWriter::try_new(file, schema.clone(), Some(self.props(&schema))).map_err(pqn)?;
        for b in reader.build().map_err(pq)? {
            let b = b.map_err(|e| pq(e.into()))?;
            let files = b.column(src).as_string::<i32>();
            let old = b.column(flag).as_string::<i32>();
            let marked: StringArray = (0..b.num_rows())
                .map(|i| {
                    faults.get(files.value(i)).map(String::as_str).or_else(|| (!old.is_null(i)).then(|| old.value(i)))
                })
                .collect();
            let mut cols = b.columns().to_vec();
            cols[flag] = std::sync::Arc::new(marked);
            let b = RecordBatch::try_new(schema.clone(), cols).map_err(|e| pqn(e.into()))?;
            w.write(&b).map_err(pqn)?;
        }
        let file = w.into_inner().map_err(pqn)?;
        file.sync_all().map_err(io(&new_path))?;
        fs::rename(&new_path, path).map_err(io(&new_path))
    }

    /// Appends a batch, starting new part files at the row limit.
    pub fn write(&mut self, batch: &RecordBatch) -> Result<(), SinkError> {
        let mut batch = self.strip_partition(batch)?;
        if self.layout.delta.is_some() {
            let bad = |m: String| SinkError::Partition { drive: self.drive.clone(), message: m };
            let schema = crate::run::delta::conform_schema(&batch.schema()).map_err(bad)?;
            batch = crate::run::delta::conform_batch(&batch, &schema).map_err(|e| bad(e.to_string()))?;
        }
        let batch = &batch;
        let mut offset = 0;
        while offset < batch.num_rows() {
            if self.writer.is_none() {
                self.open(batch)?;
            }
            let room = self.layout.max_rows_per_file - self.rows_in_file;
            let n = room.min(batch.num_rows() - offset);
            let slice = batch.slice(offset, n);
            let path = self.tmp.clone();
            self.writer.as_mut().expect("open").write(&slice).map_err(|source| SinkError::Parquet { path, source })?;
            self.rows_in_file += n;
            self.rows += n as u64;
            offset += n;
            if self.rows_in_file >= self.layout.max_rows_per_file {
                self.close_file()?;
            }
        }
        Ok(())
    }

    fn close_file(&mut self) -> Result<(), SinkError> {
        if let Some(w) = self.writer.take() {
            let path = self.tmp.clone();
            let file = w.into_inner().map_err(|source| SinkError::Parquet { path: path.clone(), source })?;
            file.sync_all().map_err(io(&path))?;
        }
        Ok(())
    }

    /// Closes the last file and moves the drive's folder into place, replacing older files of
    /// the same drive in one step. A drive without rows removes its old partition. Returns
    /// (rows, files).
    pub fn commit(mut self) -> Result<(u64, usize), SinkError> {
        self.close_file()?;
        if let Some(table) = self.layout.delta.clone() {
            return self.commit_delta(&table);
        }
        let dest = self.final_dir();
        let mut stale = self.other_partitions((self.files > 0).then_some(dest.as_path()));
        if self.files > 0 {
            if let Some(parent) = dest.parent() {
                fs::create_dir_all(parent).map_err(io(parent))?;
            }
            crate::run::commit::replace_dir(&self.tmp, &dest).map_err(io(&dest))?;
        } else if dest.exists() {
            stale.push(dest);
        }
        crate::run::commit::remove_dirs(&stale).map_err(io(&self.tmp))?;
        Ok((self.rows, self.files))
    }

    /// Uploads the drive's files into its Delta table and commits them there, replacing the
    /// drive's old files in one log entry ([`crate::run::delta`]); records the commit for the
    /// drive's manifest entry.
    fn commit_delta(self, table: &crate::run::delta::Table) -> Result<(u64, usize), SinkError> {
        // Each file's footer, read once: its rows, and the first one's schema.
        let metas = (0..self.files)
            .map(|k| parquet_meta(&self.tmp.join(format!("part-{k:05}.parquet"))))
            .collect::<Result<Vec<_>, _>>()?;
        let schema = match metas.first() {
            None => None,
            Some(meta) => Some(
                parquet::arrow::parquet_to_arrow_schema(meta.file_metadata().schema_descr(), None)
                    .map_err(|source| SinkError::Parquet { path: self.tmp.join("part-00000.parquet"), source })?,
            ),
        };
        // The drive is a partition column, as in the Hive folders' names, unless the rows have
        // a `drive` column of their own (the metrics table's).
        let mut columns: Vec<String> = self.layout.partition_by.iter().cloned().collect();
        let mut values = std::collections::BTreeMap::new();
        let mut folder = String::new();
        if let (Some(col), Some(v)) = (&self.layout.partition_by, &self.partition) {
            folder = format!("{col}={}/", plain_name(v));
            values.insert(col.clone(), v.clone());
        }
        folder += &format!("drive={}", plain_name(&self.drive));
        if schema.as_ref().is_none_or(|s| s.field_with_name("drive").is_err()) {
            columns.push("drive".into());
            values.insert("drive".to_string(), self.drive.clone());
        }
        let tag = crate::run::delta::commit_tag();
        let mut adds = Vec::with_capacity(self.files);
        for (k, meta) in metas.iter().enumerate() {
            let local = self.tmp.join(format!("part-{k:05}.parquet"));
            let rows = meta.file_metadata().num_rows() as u64;
            let path = format!("{folder}/part-{tag}-{k:05}.parquet");
            let bytes = table.upload(&local, &path)?;
            adds.push(crate::run::delta::AddFile { path, partition_values: values.clone(), bytes, rows });
        }
        table.commit_drive(&self.drive, &adds, schema.as_ref(), &columns)?;
        let _ = fs::remove_dir_all(&self.tmp);
        if !adds.is_empty() {
            let files = adds.iter().map(|a| (a.path.clone(), a.bytes)).collect();
            let partition = format!("{}/{folder}", self.layout.table);
            crate::run::delta::record(
                &self.drive,
                crate::run::delta::Committed { table: table.location().to_string(), partition, files },
            );
        }
        Ok((self.rows, self.files))
    }

    /// Drops the temporary files (the drive failed).
    pub fn abort(mut self) {
        self.writer = None;
        let _ = fs::remove_dir_all(&self.tmp);
    }
}

/// A partition value as a folder name of a Delta table's file paths: characters other than
/// ASCII letters, digits, `-`, `_` and `.` become `_`. Readers take the values from the log,
/// not from the paths, and each commit's files have names of their own, so the paths need not
/// be one to one.
fn plain_name(v: &str) -> String {
    v.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect()
}

fn parquet_meta(path: &Path) -> Result<parquet::file::metadata::ParquetMetaData, SinkError> {
    use parquet::file::reader::FileReader;
    let file = File::open(path).map_err(io(path))?;
    let reader = parquet::file::reader::SerializedFileReader::new(file)
        .map_err(|source| SinkError::Parquet { path: path.to_path_buf(), source })?;
    Ok(reader.metadata().clone())
}

/// zstd level of pixel and image columns.
const BYTES_ZSTD_LEVEL: i32 = 1;

/// Rows per batch when a part file is rewritten to flag faulted rows.
const REWRITE_BATCH_ROWS: usize = 64;

use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

/// Whether a part file holds rows of a faulted source file (reads only `source_file`).
fn part_has_faulted_rows(path: &Path, faults: &std::collections::HashMap<String, String>) -> Result<bool, SinkError> {
    use arrow::array::AsArray;
    let pq = |source| SinkError::Parquet { path: path.to_path_buf(), source };
    let builder = ParquetRecordBatchReaderBuilder::try_new(File::open(path).map_err(io(path))?).map_err(pq)?;
    let Ok(src) = builder.schema().index_of("source_file") else { return Ok(false) };
    if builder.schema().index_of("file_fault").is_err() {
        return Ok(false);
    }
    let mask = parquet::arrow::ProjectionMask::roots(builder.parquet_schema(), [src]);
    for b in builder.with_projection(mask).build().map_err(pq)? {
        let b = b.map_err(|e| pq(e.into()))?;
        let files = b.column(0).as_string::<i32>();
        if files.iter().flatten().any(|f| faults.contains_key(f)) {
            return Ok(true);
        }
    }
    Ok(false)
}

/// Leaf columns of byte fields (binary, or lists of `uint8`): pixels and images.
fn byte_columns(schema: &arrow::datatypes::Schema) -> Vec<ColumnPath> {
    use arrow::datatypes::DataType;
    let is_bytes = |t: &DataType| match t {
        DataType::Binary | DataType::LargeBinary | DataType::FixedSizeBinary(_) => true,
        DataType::FixedSizeList(f, _) | DataType::List(f) | DataType::LargeList(f) => f.data_type() == &DataType::UInt8,
        _ => false,
    };
    let bytes: Vec<&str> =
        schema.fields().iter().filter(|f| is_bytes(f.data_type())).map(|f| f.name().as_str()).collect();
    if bytes.is_empty() {
        return Vec::new();
    }
    let Ok(descr) = parquet::arrow::ArrowSchemaConverter::new().convert(schema) else { return Vec::new() };
    (0..descr.num_columns())
        .filter(|&i| bytes.contains(&descr.get_column_root(i).name()))
        .map(|i| descr.column(i).path().clone())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{ArrayRef, Int64Array};
    use std::sync::Arc;

    fn layout(root: &Path) -> Layout {
        Layout {
            root: root.into(),
            table: "t".into(),
            max_rows_per_file: 100,
            row_group_rows: 10,
            row_group_bytes: 1 << 20,
            zstd_level: 3,
            kind: TableKind::Selected,
            partition_by: None,
            delta: None,
        }
    }

    fn batch(v: &[i64]) -> RecordBatch {
        let col: ArrayRef = Arc::new(Int64Array::from(v.to_vec()));
        RecordBatch::try_from_iter([("x", col)]).unwrap()
    }

    fn rows(dir: &Path) -> usize {
        let mut n = 0;
        for e in fs::read_dir(dir).unwrap() {
            let f = File::open(e.unwrap().path()).unwrap();
            let r = ParquetRecordBatchReaderBuilder::try_new(f).unwrap().build().unwrap();
            n += r.map(|b| b.unwrap().num_rows()).sum::<usize>();
        }
        n
    }

    #[test]
    fn a_commit_replaces_the_old_partition_and_leaves_nothing_behind() {
        let tmp = tempfile::tempdir().unwrap();
        for n in [5usize, 3] {
            let mut w = DriveWriter::new(layout(tmp.path()), "d 1");
            w.write(&batch(&vec![1; n])).unwrap();
            assert_eq!(w.commit().unwrap(), (n as u64, 1));
            assert_eq!(rows(&tmp.path().join("t/drive=d%201")), n);
        }
        let names: Vec<String> = fs::read_dir(tmp.path().join("t"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into())
            .collect();
        assert_eq!(names, vec!["drive=d%201".to_string()]);
        // No rows: the old partition goes.
        let w = DriveWriter::new(layout(tmp.path()), "d 1");
        assert_eq!(w.commit().unwrap(), (0, 0));
        assert!(!tmp.path().join("t/drive=d%201").exists());
    }

    fn split_batch(split: &str, n: usize) -> RecordBatch {
        let x: ArrayRef = Arc::new(Int64Array::from(vec![1; n]));
        let s: ArrayRef = Arc::new(arrow::array::StringArray::from(vec![split; n]));
        RecordBatch::try_from_iter([("x", x), ("split", s)]).unwrap()
    }

    #[test]
    fn a_partition_column_is_a_folder_level_and_a_drive_that_moves_leaves_nothing_behind() {
        let tmp = tempfile::tempdir().unwrap();
        let l = Layout { partition_by: Some("split".into()), ..layout(tmp.path()) };
        for split in ["train", "validation"] {
            let mut w = DriveWriter::new(l.clone(), "d");
            w.write(&split_batch(split, 3)).unwrap();
            w.commit().unwrap();
            let dir = tmp.path().join(format!("t/split={split}/drive=d"));
            assert_eq!(rows(&dir), 3);
            // The column is the folder, not in the file.
            let f = File::open(fs::read_dir(&dir).unwrap().next().unwrap().unwrap().path()).unwrap();
            let r = ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
            assert_eq!(r.schema().fields().len(), 1);
        }
        assert!(!tmp.path().join("t/split=train/drive=d").exists());
        let mut w = DriveWriter::new(l, "d");
        w.write(&split_batch("train", 1)).unwrap();
        let err = w.write(&split_batch("test", 1)).unwrap_err().to_string();
        assert_eq!(err, "drive d: rows of one drive have `split` `train` and `test`");
    }

    #[test]
    fn a_drive_committed_to_a_delta_table_moves_split_in_one_entry_and_is_recorded() {
        let tmp = tempfile::tempdir().unwrap();
        let table = crate::run::delta::open(tmp.path().join("delta/t").to_str().unwrap()).unwrap();
        let l = Layout { partition_by: Some("split".into()), delta: Some(table.clone()), ..layout(tmp.path()) };
        for split in ["train", "validation"] {
            let mut w = DriveWriter::new(l.clone(), "d 1");
            w.write(&split_batch(split, 3)).unwrap();
            assert_eq!(w.commit().unwrap(), (3, 1));
            let files = table.files_of("d 1").unwrap();
            assert_eq!(files.len(), 1, "{files:?}");
            assert!(files[0].0.starts_with(&format!("split={split}/drive=d_1/part-")), "{files:?}");
            // The file holds the rows, without the partition columns.
            let f = File::open(tmp.path().join("delta/t").join(&files[0].0)).unwrap();
            let r = ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
            assert_eq!(r.schema().fields().len(), 1);
            let recorded = crate::run::delta::take_committed("d 1");
            assert_eq!(recorded.len(), 1);
            assert_eq!(recorded[0].partition, format!("t/split={split}/drive=d_1"));
        }
        // The drive's partition values are its id, as given.
        let log = fs::read_to_string(tmp.path().join("delta/t/_delta_log/00000000000000000001.json")).unwrap();
        assert!(log.contains(r#""partitionValues":{"drive":"d 1","split":"validation"}"#), "{log}");
        assert!(log.contains(r#""remove""#), "{log}");
        // Nothing stays under the rows' root.
        assert!(!tmp.path().join("t").exists() || fs::read_dir(tmp.path().join("t")).unwrap().next().is_none());
    }

    #[test]
    fn byte_columns_get_no_dictionary() {
        let schema = crate::domain::schema::frames_schema(8, 8);
        let paths: Vec<String> = byte_columns(&schema).iter().map(|p| p.string()).collect();
        assert_eq!(paths, vec!["pixels".to_string()]);
    }
}
