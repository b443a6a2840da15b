//! `parquet_sink`: writes its input as a Hive-partitioned Parquet table (see
//! [`crate::sinks::parquet`]): rows as they arrive into the drive's hidden folder, faulted
//! files' rows flagged and the drive committed when its input ends the drive.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::record_batch::RecordBatch;
use serde::Deserialize;

use super::StageKind;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::domain::schema::{AfterRun, TableKind};
use crate::sinks::parquet::{DriveWriter, Layout};
use crate::stage::{DriveCtx, InputSlot, Instance, Issue, Operator, Out, Port, Reason, Stage, WorkerCtx};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "parquet_sink",
    inputs: &[InputSlot::ANY],
    parse,
    keys: super::keys_of::<SinkSpec>,
    counters: &[],
};

/// `parquet_sink` configuration.
#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SinkSpec {
    /// Table (folder) name under the pipeline's output.
    pub table: String,
    /// Rows per file.
    #[serde(default = "default_max_rows")]
    pub max_rows_per_file: usize,
    /// Rows per row group.
    #[serde(default = "default_row_group")]
    pub row_group_rows: usize,
    /// Bytes per row group (the writer's estimate of the encoded size); bounds the memory a
    /// table of large rows (frames) holds before a row group is flushed.
    #[serde(default = "default_row_group_bytes")]
    pub row_group_bytes: usize,
    /// zstd compression level (1 to 22).
    #[serde(default = "default_level")]
    pub zstd_level: i32,
    /// A string column with one value per drive (`split`) written as a partition level above
    /// the drive: `table/split=train/drive=X/`.
    #[serde(default)]
    pub partition_by: Option<String>,
    /// After the run, describe the table in `<table>/_dataset.json` (frame rate and shape,
    /// labels and units, per split: drives, clips, hours, label statistics and histograms).
    #[serde(default)]
    pub describe: bool,
}

fn default_max_rows() -> usize {
    4_000_000
}
fn default_row_group() -> usize {
    1 << 20
}
/// A sink holds its row group in memory until it is flushed. With frames, this is what bounds
/// a worker's memory: 4 MiB is about 25 frames of 256 x 256, written as row groups of about
/// 5 MiB (the writer's estimate leaves out the page being filled). With 16 MiB, dashflow's
/// heap stayed flat over a one-minute drive but grew by a third over a ten-minute one
/// (mimalloc's peak commit 63 against 96 MiB; 4 MiB: 64 against 64 MiB;
/// `bench_video_memory.py`).
fn default_row_group_bytes() -> usize {
    4 << 20
}
fn default_level() -> i32 {
    3
}

fn parse(node: &Node, ctx: &mut Ctx<'_>, inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: SinkSpec = stage_config(node, ctx.problems)?;
    let pos = |k: &str| super::pos_of(node, k);
    let mut ok = true;
    if spec.table.is_empty() || spec.table.starts_with(['.', '_']) || spec.table.contains(['/', '\\']) {
        ctx.problems.at(
            pos("table"),
            format!("table name `{}` must be a plain folder name not starting with `.` or `_`", spec.table),
        );
        ok = false;
    }
    if spec.table == TableKind::Quarantine.name() {
        ctx.problems.at(pos("table"), "table `quarantine` is reserved for the run's bad-input report");
        ok = false;
    }
    if spec.max_rows_per_file == 0 || spec.row_group_rows == 0 || spec.row_group_bytes == 0 {
        ctx.problems.at(node.pos, "`max_rows_per_file`, `row_group_rows` and `row_group_bytes` must be at least 1");
        ok = false;
    }
    if !(1..=22).contains(&spec.zstd_level) {
        ctx.problems.at(pos("zstd_level"), format!("`zstd_level` {} is outside 1..=22", spec.zstd_level));
        ok = false;
    }
    let input = inputs.first()?;
    if let Some(col) = &spec.partition_by {
        match input.schema.field_with_name(col).map(|f| f.data_type().clone()) {
            Ok(arrow::datatypes::DataType::Utf8) => {}
            Ok(t) => {
                ctx.problems.at(pos("partition_by"), format!("`partition_by` column `{col}` is {t}, not a string"));
                ok = false;
            }
            Err(_) => {
                let names: Vec<&str> = input.schema.fields().iter().map(|f| f.name().as_str()).collect();
                let hint = match crate::config::de::suggest(col, names.iter().copied()) {
                    Some(s) => format!(", did you mean `{s}`?"),
                    None => " (a `split` stage adds `split`)".into(),
                };
                ctx.problems.at(pos("partition_by"), format!("input `{}` has no column `{col}`{hint}", input.name));
                ok = false;
            }
        }
    }
    let delta = match ctx.tables.delta_table(&spec.table) {
        Some(Ok(t)) => Some(t),
        Some(Err(e)) => {
            ctx.problems.at(pos("table"), e.to_string());
            ok = false;
            None
        }
        None => None,
    };
    ok.then(|| Arc::new(ParquetSink::new(spec, ctx.output, input.table, delta)) as Arc<dyn Stage>)
}

/// The validated stage.
#[derive(Debug)]
pub struct ParquetSink {
    layout: Layout,
    describe: bool,
}

impl ParquetSink {
    /// A sink writing `spec.table` under `root` (or committing it to the Delta table `delta`,
    /// its files written under `root` first), of rows of table kind `kind`.
    pub fn new(spec: SinkSpec, root: &Path, kind: TableKind, delta: Option<Arc<crate::run::delta::Table>>) -> Self {
        Self {
            describe: spec.describe,
            layout: Layout {
                root: root.to_path_buf(),
                table: spec.table,
                max_rows_per_file: spec.max_rows_per_file,
                row_group_rows: spec.row_group_rows,
                row_group_bytes: spec.row_group_bytes,
                zstd_level: spec.zstd_level,
                kind,
                partition_by: spec.partition_by,
                delta,
            },
        }
    }
}

impl ParquetSink {
    /// The work after the run on the table's folder `table` (the reports, `describe`); the
    /// files it names as written are in `shown` (a Delta table's location) when given.
    fn finish_folder(&self, table: &Path, shown: Option<&str>) -> Result<Option<String>, String> {
        if !table.is_dir() {
            return Ok(None);
        }
        let at = |name: &str| match shown {
            Some(s) => format!("{s}/{name}"),
            None => table.join(name).display().to_string(),
        };
        match self.layout.kind.after_run() {
            AfterRun::BenchReport => {
                let md = crate::sinks::bench::write(table)?;
                return Ok(Some(format!("benchmark report in {}:\n{md}", at("_report.md"))));
            }
            AfterRun::EventReport => {
                let md = crate::sinks::event_report::write(table)?;
                return Ok(Some(format!("event report in {}:\n{md}", at("_report.md"))));
            }
            AfterRun::Nothing => {}
        }
        if !self.describe {
            return Ok(None);
        }
        crate::sinks::describe::write(table)?;
        Ok(Some(format!("described {}", at("_dataset.json"))))
    }

    /// [`Self::finish_folder`] for a Delta table: on its files laid out as a folder beside the
    /// output (`run::delta::Table::materialize`), whose `_` files (the reports, `_dataset.json`)
    /// are then put at the table's root, where Delta readers skip them.
    fn finish_delta(&self, t: &crate::run::delta::Table) -> Result<Option<String>, String> {
        if self.layout.kind.after_run() == AfterRun::Nothing && !self.describe {
            return Ok(None);
        }
        // Named after the table, as the descriptions name it.
        let build = crate::run::commit::build_path(&self.layout.root.join(&self.layout.table));
        let dir = build.join(&self.layout.table);
        let _ = std::fs::remove_dir_all(&build);
        std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let result = t.materialize(&dir).map_err(|e| e.to_string()).and_then(|_| {
            let note = self.finish_folder(&dir, Some(t.location().trim_end_matches('/')))?;
            for e in std::fs::read_dir(&dir).map_err(|e| e.to_string())?.filter_map(|e| e.ok()) {
                let name = e.file_name().to_string_lossy().into_owned();
                if name.starts_with('_') && e.path().is_file() {
                    t.upload(&e.path(), &name).map_err(|e| e.to_string())?;
                }
            }
            Ok(note)
        });
        let _ = std::fs::remove_dir_all(&build);
        result
    }
}

impl Stage for ParquetSink {
    fn outputs(&self) -> &[Port] {
        &[]
    }

    fn writes(&self) -> Option<&str> {
        Some(&self.layout.table)
    }

    fn finish_run(&self) -> Result<Option<String>, String> {
        match &self.layout.delta {
            Some(t) => self.finish_delta(t),
            None => self.finish_folder(&self.layout.root.join(&self.layout.table), None),
        }
    }

    fn instantiate(&self, worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(SinkOp {
            layout: self.layout.clone(),
            drives: HashMap::new(),
            stop: worker.stop.clone(),
        }))
    }
}

/// A drive being written.
struct Open {
    writer: DriveWriter,
    failed: bool,
    /// Source files that ended in a fault, by path and by file name, with the reason.
    faults: HashMap<String, String>,
    /// The drive's part of the dataset statistics, gathered as its rows pass.
    parts: std::collections::BTreeMap<crate::domain::stats::Key, crate::domain::stats::Part>,
}

struct SinkOp {
    layout: Layout,
    drives: HashMap<u64, Open>,
    stop: crate::stage::StopFlag,
}

impl SinkOp {
    fn open(&mut self, drive: &DriveCtx) -> &mut Open {
        self.drives.entry(drive.seq).or_insert_with(|| Open {
            writer: DriveWriter::new(self.layout.clone(), &drive.id),
            failed: false,
            faults: HashMap::new(),
            parts: Default::default(),
        })
    }
}

impl Operator for SinkOp {
    fn on_drive_start(&mut self, drive: &DriveCtx, _out: &mut Out) {
        self.open(drive);
    }

    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, out: &mut Out) {
        let by_split = self.layout.partition_by.as_deref() == Some("split");
        let table = self.layout.table.clone();
        let d = self.open(drive);
        if d.failed || batch.num_rows() == 0 {
            return;
        }
        if let Err(e) = d.writer.write(batch) {
            d.failed = true;
            out.issue(Issue::new(drive, Reason::WriteFailed, e.to_string()));
            return;
        }
        if let Some(kind) = crate::domain::stats::Kind::of(&batch.schema()) {
            // Per split where the table is partitioned by it, as the statistics of the
            // committed partitions are (`split=S/drive=D`).
            let split = by_split
                .then(|| batch.column_by_name("split"))
                .flatten()
                .and_then(|c| arrow::array::AsArray::as_string_opt::<i32>(c.as_ref()).map(|s| s.value(0).to_string()));
            let group = split.as_deref().unwrap_or("all");
            kind.add(batch, &table, group, &drive.id, &mut d.parts);
        }
    }

    fn on_file_fault(&mut self, drive: &DriveCtx, _input: usize, fault: &Arc<Issue>, _out: &mut Out) {
        let Some(file) = &fault.file else { return };
        // Tables name source files by path or by file name.
        let reason = fault.reason.as_str().to_string();
        let d = self.open(drive);
        d.faults.insert(file.clone(), reason.clone());
        if let Some(name) = PathBuf::from(file).file_name() {
            d.faults.insert(name.to_string_lossy().into_owned(), reason);
        }
    }

    fn on_drive_end(&mut self, drive: &DriveCtx, out: &mut Out) {
        let Some(mut d) = self.drives.remove(&drive.seq) else { return };
        // A failed drive, or one in flight when the run was asked to stop, leaves nothing.
        if d.failed || self.stop.is_set() {
            d.writer.abort();
            return;
        }
        if let Err(e) = d.writer.flag_faulted_files(&d.faults) {
            out.issue(Issue::new(drive, Reason::WriteFailed, e.to_string()));
            d.writer.abort();
            return;
        }
        match d.writer.commit() {
            Ok((rows, files)) => {
                tracing::debug!(drive = %drive.id, table = %self.layout.table, rows, files, "committed");
                out.table_stat(&self.layout.table, rows, files);
                out.drive_stats(std::mem::take(&mut d.parts));
            }
            Err(e) => out.issue(Issue::new(drive, Reason::CommitFailed, e.to_string())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::harness::Harness;
    use arrow::array::{ArrayRef, StringArray, UInt64Array};

    fn rows(files: &[&str]) -> RecordBatch {
        let n = files.len() as u64;
        let cols: Vec<(&str, ArrayRef)> = vec![
            ("source_file", Arc::new(StringArray::from(files.to_vec()))),
            ("n", Arc::new(UInt64Array::from_iter_values(0..n))),
            ("file_fault", Arc::new(StringArray::from(vec![None::<&str>; files.len()]))),
        ];
        RecordBatch::try_from_iter_with_nullable(cols.into_iter().map(|(k, v)| (k, v, true))).unwrap()
    }

    fn sink(root: &Path) -> ParquetSink {
        let spec = SinkSpec {
            table: "t".into(),
            max_rows_per_file: 3,
            row_group_rows: 2,
            row_group_bytes: 1 << 20,
            zstd_level: 3,
            partition_by: None,
            describe: false,
        };
        ParquetSink::new(spec, root, TableKind::Selected, None)
    }

    impl ParquetSink {
        fn spec(&self) -> SinkSpec {
            SinkSpec {
                table: self.layout.table.clone(),
                max_rows_per_file: self.layout.max_rows_per_file,
                row_group_rows: self.layout.row_group_rows,
                row_group_bytes: self.layout.row_group_bytes,
                zstd_level: self.layout.zstd_level,
                partition_by: self.layout.partition_by.clone(),
                describe: self.describe,
            }
        }
    }

    fn read(dir: &Path) -> Vec<(String, Option<String>)> {
        use arrow::array::{Array, AsArray};
        let mut parts: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
        parts.sort();
        let mut out = Vec::new();
        for p in parts {
            let r =
                parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(p).unwrap())
                    .unwrap()
                    .build()
                    .unwrap();
            for b in r {
                let b = b.unwrap();
                let (f, flag) = (b.column(0).as_string::<i32>(), b.column(2).as_string::<i32>());
                for i in 0..b.num_rows() {
                    out.push((f.value(i).to_string(), (!flag.is_null(i)).then(|| flag.value(i).to_string())));
                }
            }
        }
        out
    }

    // A drive's statistics were read back from its committed Parquet files; they are now
    // gathered as its rows pass, and equal what the files give.
    #[test]
    fn the_statistics_gathered_on_the_way_equal_those_of_the_committed_files() {
        use arrow::array::{BooleanArray, Float64Array};
        let tmp = tempfile::tempdir().unwrap();
        let spec = SinkSpec { partition_by: Some("split".into()), ..sink(tmp.path()).spec() };
        let mut h = Harness::new(&ParquetSink::new(spec, tmp.path(), TableKind::Selected, None));
        let d = DriveCtx::new(0, "d", tmp.path());
        h.start(&d);
        for k in 0..3 {
            let n = 4;
            let cols: Vec<(&str, ArrayRef)> = vec![
                (
                    "speed_kmh",
                    Arc::new(Float64Array::from_iter(
                        (0..n).map(|i| (i % 3 != 0).then_some(k as f64 + i as f64 * 0.7)),
                    )),
                ),
                ("lead_present", Arc::new(BooleanArray::from_iter((0..n).map(|i| Some(i % 2 == 0))))),
                ("augmentation", Arc::new(StringArray::from(vec![None, None, Some("flip"), None]))),
                ("split", Arc::new(StringArray::from(vec!["train"; n]))),
            ];
            h.batch(&d, 0, &RecordBatch::try_from_iter(cols).unwrap());
        }
        let out = h.end(&d);
        assert!(!out.parts.is_empty());
        let read = crate::domain::stats::drive_stats(tmp.path(), "d", &["t/split=train/drive=d".into()]).unwrap();
        assert_eq!(out.parts, read);
    }

    #[test]
    fn commits_at_drive_end_and_flags_the_rows_of_faulted_files() {
        let tmp = tempfile::tempdir().unwrap();
        let mut h = Harness::new(&sink(tmp.path()));
        let d = DriveCtx::new(0, "d", tmp.path());
        h.start(&d);
        h.batch(&d, 0, &rows(&["a.mp4", "a.mp4", "b.mp4", "b.mp4"]));
        let fault = Issue::new(&d, Reason::Truncated, "cut").file(Path::new("/x/b.mp4"));
        h.fault(&d, 0, fault);
        h.batch(&d, 0, &rows(&["b.mp4"]));
        assert!(!tmp.path().join("t/drive=d").exists(), "committed before the drive ended");
        let out = h.end(&d);
        assert_eq!(crate::stage::harness::table_stat(&out, "t"), (5, 2));
        let got = read(&tmp.path().join("t/drive=d"));
        let flagged: Vec<bool> = got.iter().map(|(_, f)| f.as_deref() == Some("truncated")).collect();
        assert_eq!(flagged, vec![false, false, true, true, true]);
    }

    #[test]
    fn drives_interleave_without_mixing() {
        let tmp = tempfile::tempdir().unwrap();
        let mut h = Harness::new(&sink(tmp.path()));
        let (a, b) = (DriveCtx::new(0, "a", tmp.path()), DriveCtx::new(1, "b", tmp.path()));
        h.start(&a);
        h.start(&b);
        h.batch(&a, 0, &rows(&["a"]));
        h.batch(&b, 0, &rows(&["b", "b"]));
        h.end(&b);
        assert!(!tmp.path().join("t/drive=a").exists());
        h.end(&a);
        assert_eq!(read(&tmp.path().join("t/drive=a")).len(), 1);
        assert_eq!(read(&tmp.path().join("t/drive=b")).len(), 2);
    }
}
