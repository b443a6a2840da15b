//! Rows held on disk until a drive's end: an Arrow IPC file written batch by batch and read back
//! batch by batch, so a stage that cannot emit a drive's rows before its end (`align` waiting
//! for the drive's clock offset) holds a few batches in memory, not the drive. The file lives in
//! a hidden folder of the output (`OUT/.spill/.drive=ID.tmp-PID/`, removed when read back or,
//! after a crash, by the next run's clean-up).

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};

use arrow::datatypes::SchemaRef;
use arrow::ipc::reader::FileReader;
use arrow::ipc::writer::FileWriter;
use arrow::record_batch::RecordBatch;

/// A drive's rows being written.
pub struct Spill {
    dir: PathBuf,
    writer: FileWriter<BufWriter<File>>,
    rows: u64,
}

fn err(p: &Path, e: impl std::fmt::Display) -> String {
    format!("{}: {e}", p.display())
}

impl Spill {
    /// Starts the spill file of drive `id` under `root` (the pipeline's output).
    pub fn create(root: &Path, id: &str, schema: &SchemaRef) -> Result<Self, String> {
        let dir = root.join(".spill").join(format!(
            ".drive={}.tmp-{}",
            crate::run::drive::partition_value(id),
            std::process::id()
        ));
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(|e| err(&dir, e))?;
        }
        std::fs::create_dir_all(&dir).map_err(|e| err(&dir, e))?;
        let path = dir.join("rows.arrow");
        let file = File::create(&path).map_err(|e| err(&path, e))?;
        let writer = FileWriter::try_new(BufWriter::with_capacity(1 << 20, file), schema).map_err(|e| err(&path, e))?;
        Ok(Self { dir, writer, rows: 0 })
    }

    /// Appends a batch.
    pub fn write(&mut self, batch: &RecordBatch) -> Result<(), String> {
        self.rows += batch.num_rows() as u64;
        self.writer.write(batch).map_err(|e| err(&self.dir, e))
    }

    /// Rows written.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Ends writing and opens the rows for reading back.
    pub fn finish(mut self) -> Result<SpillReader, String> {
        self.writer.finish().map_err(|e| err(&self.dir, e))?;
        let path = self.dir.join("rows.arrow");
        let file = File::open(&path).map_err(|e| err(&path, e))?;
        let reader = FileReader::try_new(BufReader::with_capacity(1 << 20, file), None).map_err(|e| err(&path, e))?;
        Ok(SpillReader { dir: self.dir.clone(), reader })
    }
}

impl Spill {
    /// Drops the rows (the drive failed).
    pub fn abort(self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// A drive's rows being read back; the file goes when this is dropped.
pub struct SpillReader {
    dir: PathBuf,
    reader: FileReader<BufReader<File>>,
}

impl SpillReader {
    /// The next batch, in the order written.
    pub fn next_batch(&mut self) -> Option<Result<RecordBatch, String>> {
        self.reader.next().map(|r| r.map_err(|e| err(&self.dir, e)))
    }
}

impl Drop for SpillReader {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
        // The `.spill` folder too, once no drive holds rows in it.
        if let Some(parent) = self.dir.parent() {
            let _ = std::fs::remove_dir(parent);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{ArrayRef, Int64Array};
    use std::sync::Arc;

    #[test]
    fn rows_come_back_in_order_and_the_file_goes() {
        let tmp = tempfile::tempdir().unwrap();
        let b = |v: i64| {
            let c: ArrayRef = Arc::new(Int64Array::from(vec![v, v + 1]));
            RecordBatch::try_from_iter([("x", c)]).unwrap()
        };
        let mut s = Spill::create(tmp.path(), "d 1", &b(0).schema()).unwrap();
        for v in [0, 10, 20] {
            s.write(&b(v)).unwrap();
        }
        assert_eq!(s.rows(), 6);
        let mut r = s.finish().unwrap();
        let mut got = Vec::new();
        while let Some(batch) = r.next_batch() {
            got.push(batch.unwrap());
        }
        assert_eq!(got, vec![b(0), b(10), b(20)]);
        drop(r);
        assert!(!tmp.path().join(".spill").exists());
    }
}
