//! The benchmark report of a metrics table (what a `score` stage writes, a row per model and
//! clip): after the run, the clips' sums are added up per model and split and per model, and
//! written beside the table, where a dataset reader does not take them for part files:
//! `_summary.parquet` (the same schema, levels `split` and `model`), `_report.md` (a table per
//! split laid out as the paper's: a row per score, a column per model) and `_report.json`.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;

use arrow::record_batch::RecordBatch;
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::{Value, json};

use crate::metrics::{METRICS, Row, Scores};

/// The report's numbers: per model, per split (`None`: every split) the summed scores and the
/// clips in them.
#[derive(Debug, Default)]
pub struct Report {
    /// (model, split) -> (clips, scores).
    pub cells: BTreeMap<(String, Option<String>), (u64, Scores)>,
}

impl Report {
    /// Adds the clip rows of a metrics table.
    pub fn add(&mut self, rows: &[Row]) {
        for r in rows.iter().filter(|r| r.level == "clip") {
            for split in [r.split.clone(), None] {
                let cell = self.cells.entry((r.model.clone(), split)).or_default();
                cell.0 += 1;
                cell.1.merge(&r.scores);
            }
        }
    }

    fn models(&self) -> Vec<&str> {
        let mut m: Vec<&str> = self.cells.keys().map(|(m, _)| m.as_str()).collect();
        m.dedup();
        m
    }

    fn splits(&self) -> Vec<Option<&str>> {
        let mut s: Vec<Option<&str>> = self.cells.keys().filter_map(|(_, s)| s.as_deref().map(Some)).collect();
        s.sort();
        s.dedup();
        s.push(None);
        s
    }

    /// The summary rows: per model and split, then per model.
    pub fn rows(&self) -> Vec<Row> {
        let mut rows: Vec<Row> = self
            .cells
            .iter()
            .map(|((model, split), (_, scores))| Row {
                level: if split.is_some() { "split" } else { "model" },
                model: model.clone(),
                split: split.clone(),
                drive: None,
                clip_id: None,
                scores: *scores,
            })
            .collect();
        rows.sort_by_key(|r| (r.split.is_none(), r.split.clone(), r.model.clone()));
        rows
    }

    /// The paper-style tables, one per split and one over all.
    pub fn markdown(&self) -> String {
        let models = self.models();
        let mut md = String::from("# Benchmark: models against CAN ground truth\n\n");
        md.push_str("Mean squared errors in the labels' units squared; lead distance and relative speed only on frames with a lead car; accuracies from 0 to 1.\n");
        for split in self.splits() {
            let key = |m: &str| (m.to_string(), split.map(String::from));
            let (clips, frames) =
                models.first().and_then(|m| self.cells.get(&key(m))).map_or((0, 0), |(c, s)| (*c, s.frames));
            let title = split.map_or("All splits".to_string(), |s| format!("Split `{s}`"));
            md.push_str(&format!(
                "\n## {title} ({clips} clips, {frames} frames)\n\n| Score | {} |\n|---|{}\n",
                models.join(" | "),
                "---:|".repeat(models.len())
            ));
            for (k, m) in METRICS.iter().enumerate() {
                let cells: Vec<String> = models
                    .iter()
                    .map(|model| match self.cells.get(&key(model)).and_then(|c| c.1.sums[k].value()) {
                        Some(v) => format!("{v:.3}"),
                        None => "–".into(),
                    })
                    .collect();
                md.push_str(&format!("| {} | {} |\n", m.title, cells.join(" | ")));
            }
        }
        md
    }

    /// The same numbers for machines.
    pub fn json(&self) -> Value {
        let mut splits = serde_json::Map::new();
        for split in self.splits() {
            let mut by_model = serde_json::Map::new();
            for model in self.models() {
                let Some((clips, s)) = self.cells.get(&(model.to_string(), split.map(String::from))) else { continue };
                let mut v = json!({"clips": clips, "frames": s.frames});
                for (k, m) in METRICS.iter().enumerate() {
                    v[m.column] = json!(s.sums[k].value());
                    v[format!("n_{}", m.label)] = json!(s.sums[k].n);
                }
                by_model.insert(model.to_string(), v);
            }
            splits.insert(split.unwrap_or("all").to_string(), Value::Object(by_model));
        }
        json!({"models": self.models(), "splits": splits})
    }
}

/// Reads the clip rows of the metrics table at `table`.
pub fn read(table: &Path) -> Result<Report, String> {
    let mut report = Report::default();
    each_batch(table, &mut |batch| {
        report.add(&crate::metrics::from_batch(batch)?);
        Ok(())
    })?;
    Ok(report)
}

/// Calls `f` on every record batch of every part file of the table at `table`; an error names
/// the file.
pub fn each_batch(table: &Path, f: &mut dyn FnMut(&RecordBatch) -> Result<(), String>) -> Result<(), String> {
    let err = |p: &Path, e: &dyn std::fmt::Display| format!("{}: {e}", p.display());
    for (_, _, path) in crate::sinks::describe::parts(table).map_err(|e| err(table, &e))? {
        let file = File::open(&path).map_err(|e| err(&path, &e))?;
        let reader =
            ParquetRecordBatchReaderBuilder::try_new(file).and_then(|b| b.build()).map_err(|e| err(&path, &e))?;
        for batch in reader {
            let batch = batch.map_err(|e| err(&path, &e))?;
            f(&batch).map_err(|e| err(&path, &e))?;
        }
    }
    Ok(())
}

/// Writes `bytes` to `name` in `table` atomically (a temporary file renamed into place).
pub fn put(table: &Path, name: &str, bytes: &[u8]) -> Result<(), String> {
    let path = table.join(name);
    let tmp = table.join(format!(".{name}.tmp-{}", std::process::id()));
    std::fs::write(&tmp, bytes)
        .and_then(|_| std::fs::rename(&tmp, &path))
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// Writes the report of the metrics table at `table` beside it (each file atomically);
/// returns the Markdown.
pub fn write(table: &Path) -> Result<String, String> {
    let report = read(table)?;
    let put = |name: &str, bytes: &[u8]| put(table, name, bytes);
    let md = report.markdown();
    put("_report.md", md.as_bytes())?;
    put("_report.json", (serde_json::to_string_pretty(&report.json()).expect("json") + "\n").as_bytes())?;
    let batch = crate::metrics::to_batch(&report.rows());
    let mut buf = Vec::new();
    let mut w = ArrowWriter::try_new(&mut buf, batch.schema(), None).map_err(|e| e.to_string())?;
    w.write(&batch).and_then(|_| w.close().map(|_| ())).map_err(|e| e.to_string())?;
    put("_summary.parquet", &buf)?;
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::Sum;

    fn clip(model: &str, split: &str, sse: f64, n: u64) -> Row {
        let mut scores = Scores { frames: n, ..Default::default() };
        scores.sums[0] = Sum { total: sse, n };
        Row {
            level: "clip",
            model: model.into(),
            split: Some(split.into()),
            drive: Some("d".into()),
            clip_id: Some("c".into()),
            scores,
        }
    }

    #[test]
    fn sums_clips_per_split_and_per_model() {
        let mut r = Report::default();
        r.add(&[
            clip("gru", "train", 10.0, 10),
            clip("gru", "validation", 40.0, 10),
            clip("gru", "train", 0.0, 20),
            clip("baseline", "train", 5.0, 5),
        ]);
        let train = &r.cells[&("gru".to_string(), Some("train".to_string()))];
        assert_eq!((train.0, train.1.sums[0].value()), (2, Some(10.0 / 30.0)));
        let all = &r.cells[&("gru".to_string(), None)];
        assert_eq!((all.0, all.1.sums[0].value()), (3, Some(50.0 / 40.0)));
        let md = r.markdown();
        assert!(md.contains("| Score | baseline | gru |"), "{md}");
        assert!(md.contains("## Split `validation` (0 clips"), "baseline has no validation clips: {md}");
        assert_eq!(r.json()["splits"]["all"]["gru"]["mse_speed_kmh"], json!(1.25));
        let rows = r.rows();
        assert_eq!(rows.last().unwrap().level, "model");
    }
}
