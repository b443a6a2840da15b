//! `dashflow align`: every drive's camera-to-CAN clock offset, estimated as the pipeline's
//! `align` stage (with `offset: auto`) would, without building the dataset: the pipeline is cut
//! down to the stages the align stage reads, the align stage only estimates (no frames held or
//! written), and its `alignment` rows are gathered into a report.

use std::path::Path;
use std::sync::Arc;

use arrow::array::{Array, AsArray};
use arrow::datatypes::{Float64Type, Int64Type};
use serde_json::json;

use crate::domain::schema::TableKind;
use crate::engine::{self, EngineError, RunOptions};
use crate::plan::{InputRef, Pipeline, StageDecl};
use crate::stage::{InputMode, Issue, Reason};
use crate::stages::parquet_sink::{ParquetSink, SinkSpec};

/// One drive's offset.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// The drive.
    pub drive: String,
    /// The estimate, ns (camera minus CAN).
    pub estimated_ns: Option<i64>,
    /// Its confidence.
    pub confidence: f64,
    /// The signals matched.
    pub signals: String,
    /// Seconds of motion on CAN.
    pub motion_s: f64,
    /// What the dataset would get.
    pub applied_ns: Option<i64>,
    /// Where that comes from (`estimate`, `pipeline`, the drive's file, `none`).
    pub applied_from: String,
}

/// The offsets of a fleet.
#[derive(Debug, Clone, Default)]
pub struct Report {
    /// One row per drive, by drive id.
    pub rows: Vec<Row>,
    /// The drives' problems (low confidence, bad metadata, missing files).
    pub issues: Vec<Issue>,
}

impl Report {
    /// As JSON.
    pub fn to_json(&self) -> serde_json::Value {
        let rows: Vec<serde_json::Value> = self
            .rows
            .iter()
            .map(|r| {
                json!({
                    "drive": r.drive,
                    "estimated_offset_ns": r.estimated_ns,
                    "confidence": r.confidence,
                    "signals": r.signals,
                    "motion_s": r.motion_s,
                    "applied_offset_ns": r.applied_ns,
                    "applied_from": r.applied_from,
                })
            })
            .collect();
        json!({"drives": rows, "issues": self.issues})
    }
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = |v: Option<i64>| v.map_or("-".to_string(), |n| format!("{:+.3}", n as f64 / 1e9));
        writeln!(
            f,
            "{:<32} {:>10} {:>10} {:>9} {:>10}  applied",
            "drive", "estimate_s", "confidence", "motion_s", "signals"
        )?;
        for r in &self.rows {
            writeln!(
                f,
                "{:<32} {:>10} {:>10.2} {:>9.0} {:>10}  {} ({})",
                r.drive,
                s(r.estimated_ns),
                r.confidence,
                r.motion_s,
                if r.signals.is_empty() { "-" } else { &r.signals },
                s(r.applied_ns),
                r.applied_from
            )?;
        }
        for i in &self.issues {
            writeln!(f, "drive {}: [{}] {}", i.drive, i.reason, i.message)?;
        }
        Ok(())
    }
}

/// Estimates the offsets of the pipeline's drives; `None` when it has no `align` stage with
/// `offset: auto`.
pub fn estimate(p: &Pipeline, opts: &RunOptions) -> Result<Option<Report>, EngineError> {
    let targets: Vec<(usize, Arc<dyn crate::stage::Stage>)> = p
        .stages
        .iter()
        .enumerate()
        .filter_map(|(i, d)| d.stage.variant(crate::stage::Variant::EstimateOffsets).map(|v| (i, v)))
        .collect();
    if targets.is_empty() {
        return Ok(None);
    }
    // Its scratch output is a temporary name inside the pipeline's output, which it holds
    // meanwhile: a run on the output waits or refuses, and removes it if this is killed.
    let _lock = crate::run::commit::lock_output(&p.output, opts.wait_for_lock)?;
    let out = crate::run::commit::tmp_path(&p.output, "align");
    let (mut stages, index) = reduce(p, &targets);
    let mut tables = Vec::new();
    for (i, _) in &targets {
        let id = &p.stages[*i].id;
        let port = p.stages[*i]
            .stage
            .outputs()
            .iter()
            .position(|q| q.table == TableKind::Alignment)
            .expect("an alignment port");
        let table = format!("alignment_{id}");
        let spec = SinkSpec {
            table: table.clone(),
            max_rows_per_file: 1 << 20,
            row_group_rows: 1 << 16,
            row_group_bytes: 1 << 20,
            zstd_level: 1,
            partition_by: None,
            describe: false,
        };
        stages.push(StageDecl {
            id: format!("{id}_alignment"),
            kind: &crate::stages::parquet_sink::KIND,
            pos: p.stages[*i].pos,
            inputs: vec![InputRef { stage: index[*i], port, mode: InputMode::Streamed }],
            stage: Arc::new(ParquetSink::new(spec, &out, TableKind::Alignment, None)),
        });
        tables.push(table);
    }
    // Scratch tables, in local folders whatever the pipeline's format.
    let reduced = Pipeline { output: out.clone(), tables: crate::config::TableFormat::Parquet, stages, ..p.clone() };
    // Estimates only: nothing is committed for good, so the manifest is not used.
    let summary = engine::run(Arc::new(reduced), &engine::RunOptions { manifest: None, ..opts.clone() });
    let report = summary.map(|s| {
        let mut rows = Vec::new();
        for t in &tables {
            rows.extend(read_rows(&out.join(t)));
        }
        rows.sort_by(|a, b| a.drive.cmp(&b.drive));
        let issues = s
            .issues
            .into_iter()
            .filter(|i| {
                matches!(
                    i.reason,
                    Reason::OffsetNotFound | Reason::BadMetadata | Reason::NoVideoFiles | Reason::NoCanLogFiles
                )
            })
            .collect();
        Report { rows, issues }
    });
    let _ = std::fs::remove_dir_all(&out);
    report.map(Some)
}

/// The stages that the estimating variants (`targets`, by index) read, transitively, in
/// pipeline order, with the variants in place of their stages; and each stage's index in
/// that list (`usize::MAX` for one left out).
fn reduce(p: &Pipeline, targets: &[(usize, Arc<dyn crate::stage::Stage>)]) -> (Vec<StageDecl>, Vec<usize>) {
    let n = p.stages.len();
    let mut keep = vec![false; n];
    let mut stack: Vec<usize> = targets.iter().map(|t| t.0).collect();
    while let Some(i) = stack.pop() {
        if !std::mem::replace(&mut keep[i], true) {
            stack.extend(p.stages[i].inputs.iter().map(|r| r.stage));
        }
    }
    let mut index = vec![usize::MAX; n];
    let mut stages: Vec<StageDecl> = Vec::new();
    for i in (0..n).filter(|&i| keep[i]) {
        let mut d = p.stages[i].clone();
        if let Some((_, v)) = targets.iter().find(|t| t.0 == i) {
            d.stage = v.clone();
        }
        d.inputs = d.inputs.iter().map(|r| InputRef { stage: index[r.stage], ..r.clone() }).collect();
        index[i] = stages.len();
        stages.push(d);
    }
    (stages, index)
}

/// The alignment rows of a table folder (`drive=D/part-*.parquet`).
fn read_rows(table: &Path) -> Vec<Row> {
    let mut rows = Vec::new();
    let Ok(drives) = std::fs::read_dir(table) else { return rows };
    for d in drives.filter_map(|e| e.ok()).map(|e| e.path()) {
        let Some(name) = d.file_name().map(|n| n.to_string_lossy().into_owned()) else { continue };
        let Some(enc) = name.strip_prefix("drive=") else { continue };
        let drive = percent_decode(enc);
        for f in std::fs::read_dir(&d).into_iter().flatten().filter_map(|e| e.ok()).map(|e| e.path()) {
            let Ok(file) = std::fs::File::open(&f) else { continue };
            let Ok(b) = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file) else { continue };
            let Ok(reader) = b.build() else { continue };
            for batch in reader.flatten() {
                let i64s = |n: &str| batch.column_by_name(n).expect("alignment").as_primitive::<Int64Type>().clone();
                let f64s = |n: &str| batch.column_by_name(n).expect("alignment").as_primitive::<Float64Type>().clone();
                let strs = |n: &str| batch.column_by_name(n).expect("alignment").as_string::<i32>().clone();
                let (est, app) = (i64s("estimated_offset_ns"), i64s("applied_offset_ns"));
                let (conf, motion) = (f64s("confidence"), f64s("motion_s"));
                let (signals, from) = (strs("signals"), strs("applied_from"));
                for k in 0..batch.num_rows() {
                    rows.push(Row {
                        drive: drive.clone(),
                        estimated_ns: est.is_valid(k).then(|| est.value(k)),
                        confidence: conf.value(k),
                        signals: signals.value(k).to_string(),
                        motion_s: motion.value(k),
                        applied_ns: app.is_valid(k).then(|| app.value(k)),
                        applied_from: from.value(k).to_string(),
                    });
                }
            }
        }
    }
    rows
}

/// Reverses [`crate::run::drive::partition_value`].
fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%'
            && i + 2 < b.len()
            && let Ok(v) = u8::from_str_radix(&s[i + 1..i + 3], 16)
        {
            out.push(v);
            i += 3;
        } else {
            out.push(b[i]);
            i += 1;
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

#[cfg(test)]
mod tests {
    #[test]
    fn partition_names_decode() {
        assert_eq!(super::percent_decode(&crate::run::drive::partition_value("a b/c%")), "a b/c%");
    }
}
