//! Hive-partitioned Parquet datasets (`OUT/<table>/drive=<id>/part-NNNNN.parquet`, zstd) whose
//! drives are committed atomically: a drive's files are written into a hidden temporary folder
//! and renamed into place only once the drive is complete, so readers see all of a drive's
//! files or none, and a rerun replaces a drive's old files in one step.

use std::fs::{self, File};
use std::path::{Path, PathBuf};

use arrow::record_batch::RecordBatch;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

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
    /// zstd level.
    pub zstd_level: i32,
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
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SinkError + '_ {
    move |source| SinkError::Io { path: path.to_path_buf(), source }
}

/// Makes a drive id safe as a single path component.
pub fn partition_value(drive: &str) -> String {
    drive.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect()
}

impl DriveWriter {
    /// Starts the files of `drive`.
    pub fn new(layout: Layout, drive: &str) -> Self {
        let tmp = layout.root.join(&layout.table).join(format!(
            ".drive={}.tmp-{}",
            partition_value(drive),
            std::process::id()
        ));
        Self { layout, drive: drive.into(), tmp, writer: None, part: 0, rows_in_file: 0, rows: 0, files: 0 }
    }

    /// The final folder of this drive.
    pub fn final_dir(&self) -> PathBuf {
        self.layout.root.join(&self.layout.table).join(format!("drive={}", partition_value(&self.drive)))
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
        let w = ArrowWriter::try_new(file, batch.schema(), Some(self.props()))
            .map_err(|source| SinkError::Parquet { path, source })?;
        self.writer = Some(w);
        self.part += 1;
        self.files += 1;
        self.rows_in_file = 0;
        Ok(())
    }

    fn props(&self) -> WriterProperties {
        WriterProperties::builder()
            .set_compression(Compression::ZSTD(ZstdLevel::try_new(self.layout.zstd_level).unwrap_or_default()))
            .set_max_row_group_row_count(Some(self.layout.row_group_rows))
            .set_key_value_metadata(Some(vec![
                KeyValue::new("dashflow.table".into(), self.layout.table.clone()),
                KeyValue::new("dashflow.drive".into(), self.drive.clone()),
            ]))
            .build()
    }

    /// Flags the rows of source files that ended in a fault: in a table with `source_file` and
    /// `file_fault` columns, rows whose `source_file` is a key of `faults` get its value (the
    /// reason code) in `file_fault`. Rows are written before a file's fault is known, so the
    /// drive's uncommitted part files that hold such rows are rewritten here, before commit.
    pub fn flag_faulted_files(&mut self, faults: &std::collections::HashMap<String, String>) -> Result<(), SinkError> {
        use arrow::array::{Array, AsArray, StringArray};
        self.close_file()?;
        if faults.is_empty() || self.files == 0 {
            return Ok(());
        }
        for part in 0..self.part {
            let path = self.tmp.join(format!("part-{part:05}.parquet"));
            let pq = |source| SinkError::Parquet { path: path.clone(), source };
            let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
                File::open(&path).map_err(io(&path))?,
            )
            .map_err(pq)?;
            let schema = reader.schema().clone();
            let (Ok(src), Ok(flag)) = (schema.index_of("source_file"), schema.index_of("file_fault")) else {
                return Ok(());
            };
            let batches: Vec<RecordBatch> =
                reader.build().map_err(pq)?.collect::<Result<_, _>>().map_err(|e| pq(e.into()))?;
            let touched = batches.iter().any(|b| {
                let files = b.column(src).as_string::<i32>();
                (0..b.num_rows()).any(|i| faults.contains_key(files.value(i)))
            });
            if !touched {
                continue;
            }
            let new_path = path.with_extension("parquet.flagged");
            let pqn = |source| SinkError::Parquet { path: new_path.clone(), source };
            let file = File::create(&new_path).map_err(io(&new_path))?;
            let mut w = ArrowWriter::try_new(file, schema.clone(), Some(self.props())).map_err(pqn)?;
            for b in batches {
                let files = b.column(src).as_string::<i32>();
                let old = b.column(flag).as_string::<i32>();
                let marked: StringArray = (0..b.num_rows())
                    .map(|i| {
                        faults
                            .get(files.value(i))
                            .map(String::as_str)
                            .or_else(|| (!old.is_null(i)).then(|| old.value(i)))
                    })
                    .collect();
                let mut cols = b.columns().to_vec();
                cols[flag] = std::sync::Arc::new(marked);
                let b = RecordBatch::try_new(schema.clone(), cols).map_err(|e| pqn(e.into()))?;
                w.write(&b).map_err(pqn)?;
            }
            let file = w.into_inner().map_err(pqn)?;
            file.sync_all().map_err(io(&new_path))?;
            fs::rename(&new_path, &path).map_err(io(&new_path))?;
        }
        Ok(())
    }

    /// Appends a batch, starting new part files at the row limit.
    pub fn write(&mut self, batch: &RecordBatch) -> Result<(), SinkError> {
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
    /// the same drive. Returns (rows, files).
    pub fn commit(mut self) -> Result<(u64, usize), SinkError> {
        self.close_file()?;
        let dest = self.final_dir();
        let old = dest.with_file_name(format!(".drive={}.old-{}", partition_value(&self.drive), std::process::id()));
        if dest.exists() {
            fs::rename(&dest, &old).map_err(io(&dest))?;
        }
        if self.files > 0 {
            fs::rename(&self.tmp, &dest).map_err(io(&self.tmp))?;
        }
        if old.exists() {
            fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        Ok((self.rows, self.files))
    }

    /// Drops the temporary files (the drive failed).
    pub fn abort(mut self) {
        self.writer = None;
        let _ = fs::remove_dir_all(&self.tmp);
    }
}
