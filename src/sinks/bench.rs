//! The benchmark report of a metrics table (what a `score` stage writes, a row per model and
//! clip): after the run, the clips' sums are added up per model and split and per model, and
//! written beside the table, where a dataset reader does not take them for part files:
//! `_summary.parquet` (the same schema, levels `split` and `model`), `_report.md` (a table per
//! split laid out as the paper's: a row per score, a column per model) and `_report.json`.
//!
//! Every table has a reference column, the mean predictor (the training split's label means and
//! majority classes, see [`MeanPredictor`]), and a skill row per regression (1 - MSE / MSE of
//! the mean predictor on the same frames). Where models are named `run/model` (several runs
//! scored together, `dashflow bench-report`), a table per score follows in the paper's layout:
//! a row per run, a column per model.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;

use arrow::record_batch::RecordBatch;
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::{Value, json};

use crate::domain::metrics::{CLASSES, Level, METRICS, MeanPredictor, REGRESSIONS, Row, Scores};
use crate::domain::schema::TableKind;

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
        for r in rows.iter().filter(|r| r.level == Level::Clip) {
            for split in [r.split.clone(), None] {
                let cell = self.cells.entry((r.model.clone(), split)).or_default();
                cell.0 += 1;
                cell.1.merge(&r.scores);
            }
        }
    }

    /// Adds another report's cells, each model named `run/model`.
    pub fn add_run(&mut self, run: &str, other: Report) {
        for ((model, split), cell) in other.cells {
            self.cells.insert((format!("{run}/{model}"), split), cell);
        }
    }

    /// The mean predictor of `model`'s training frames (all its frames where no training
    /// split was scored), and whether it came from a training split.
    pub fn mean_predictor(&self, model: &str) -> Option<(MeanPredictor, bool)> {
        let train = self.cells.get(&(model.to_string(), Some("train".to_string())));
        match train {
            Some(c) => Some((MeanPredictor::of(&c.1), true)),
            None => self.cells.get(&(model.to_string(), None)).map(|c| (MeanPredictor::of(&c.1), false)),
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
                level: if split.is_some() { Level::Split } else { Level::Model },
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

    /// The paper-style tables, one per split and one over all, then per score a table of runs
    /// by models where several runs are scored together.
    pub fn markdown(&self) -> String {
        let models = self.models();
        let mut md = String::from("# Benchmark: models against CAN ground truth\n\n");
        md.push_str("Mean squared errors in the labels' units squared; lead distance and relative speed only on frames with a lead car; accuracies from 0 to 1. `mean predictor`: the training split's label means and majority classes, scored on the same frames; skill: 1 - MSE / MSE of the mean predictor (1 is perfect, 0 no better than the mean, below 0 worse).\n");
        let reference = models.first().and_then(|m| self.mean_predictor(m));
        if let Some((_, false)) = reference {
            md.push_str("\nNo training split was scored: the mean predictor is the mean of all scored frames.\n");
        }
        for split in self.splits() {
            let key = |m: &str| (m.to_string(), split.map(String::from));
            let (clips, frames) =
                models.first().and_then(|m| self.cells.get(&key(m))).map_or((0, 0), |(c, s)| (*c, s.frames));
            let title = split.map_or("All splits".to_string(), |s| format!("Split `{s}`"));
            md.push_str(&format!(
                "\n## {title} ({clips} clips, {frames} frames)\n\n| Score | {} | mean predictor |\n|---|{}---:|\n",
                models.join(" | "),
                "---:|".repeat(models.len())
            ));
            let mean_scores = models
                .first()
                .and_then(|m| Some(reference?.0.scores(&self.cells.get(&key(m))?.1)))
                .unwrap_or([None; 6]);
            for (k, m) in METRICS.iter().enumerate() {
                let cells: Vec<String> = models
                    .iter()
                    .map(|model| cell(self.cells.get(&key(model)).and_then(|c| c.1.sums[k].value())))
                    .collect();
                md.push_str(&format!("| {} | {} | {} |\n", m.title, cells.join(" | "), cell(mean_scores[k])));
            }
            for (j, &k) in REGRESSIONS.iter().enumerate() {
                let cells: Vec<String> = models.iter().map(|model| cell(self.skill(model, split, j))).collect();
                md.push_str(&format!("| {} skill | {} | 0 |\n", METRICS[k].label, cells.join(" | ")));
            }
        }
        md.push_str(&self.grid_markdown());
        md
    }

    /// The skill of `model` on `split` for regression `j` (in [`REGRESSIONS`] order).
    pub fn skill(&self, model: &str, split: Option<&str>, j: usize) -> Option<f64> {
        let (mean, _) = self.mean_predictor(model)?;
        mean.skill(&self.cells.get(&(model.to_string(), split.map(String::from)))?.1)[j]
    }

    /// Per score, runs by models (the paper's layout), on the validation split where there is
    /// one; empty unless models are named `run/model`.
    fn grid_markdown(&self) -> String {
        let models = self.models();
        let mut runs: Vec<&str> = models.iter().filter_map(|m| m.split_once('/').map(|p| p.0)).collect();
        let mut heads: Vec<&str> = models.iter().filter_map(|m| m.split_once('/').map(|p| p.1)).collect();
        runs.sort();
        runs.dedup();
        heads.sort();
        heads.dedup();
        if runs.is_empty() {
            return String::new();
        }
        let split = self.splits().into_iter().flatten().find(|s| *s == "validation");
        let mut md =
            format!("\n# Runs by model ({})\n", split.map_or("all splits".to_string(), |s| format!("split `{s}`")));
        let table = |title: &str, value: &dyn Fn(&str) -> Option<f64>| {
            let mut t =
                format!("\n## {title}\n\n| Run | {} |\n|---|{}\n", heads.join(" | "), "---:|".repeat(heads.len()));
            for run in &runs {
                let cells: Vec<String> = heads.iter().map(|h| cell(value(&format!("{run}/{h}")))).collect();
                t.push_str(&format!("| {run} | {} |\n", cells.join(" | ")));
            }
            t
        };
        let scores = |model: &str| self.cells.get(&(model.to_string(), split.map(String::from)));
        for (k, m) in METRICS.iter().enumerate() {
            md.push_str(&table(m.title, &|model| scores(model).and_then(|c| c.1.sums[k].value())));
        }
        for (j, &k) in REGRESSIONS.iter().enumerate() {
            md.push_str(&table(&format!("{} skill", METRICS[k].label), &|model| self.skill(model, split, j)));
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
                for (j, &k) in REGRESSIONS.iter().enumerate() {
                    v[format!("skill_{}", METRICS[k].label)] = json!(self.skill(model, split, j));
                }
                if let Some((mean, from_train)) = self.mean_predictor(model) {
                    let mut r = json!({"from_training_split": from_train, "lead_present": mean.present, "lead_rel_speed_class": CLASSES[mean.class]});
                    for (j, &k) in REGRESSIONS.iter().enumerate() {
                        r[format!("mean_{}", METRICS[k].label)] = json!(mean.means[j]);
                    }
                    for (k, score) in mean.scores(s).into_iter().enumerate() {
                        r[METRICS[k].column] = json!(score);
                    }
                    v["mean_predictor"] = r;
                }
                by_model.insert(model.to_string(), v);
            }
            splits.insert(split.unwrap_or("all").to_string(), Value::Object(by_model));
        }
        json!({"models": self.models(), "splits": splits})
    }
}

/// A score in a table: three decimals, or a dash where there is none.
fn cell(v: Option<f64>) -> String {
    v.map_or("–".to_string(), |v| format!("{v:.3}"))
}

/// Reads the clip rows of the metrics table at `table`.
pub fn read(table: &Path) -> Result<Report, String> {
    let mut report = Report::default();
    each_batch(table, &mut |batch| {
        report.add(&crate::domain::metrics::from_batch(batch)?);
        Ok(())
    })?;
    Ok(report)
}

/// Several benchmark runs in one report: each of `specs` a benchmark output folder (holding a
/// `metrics` table) or a metrics table, named by its folder (`out/bench_b1/metrics` is
/// `bench_b1`) or `NAME=FOLDER`; its models become `NAME/model`.
pub fn runs(specs: &[String]) -> Result<Report, String> {
    let mut report = Report::default();
    for spec in specs {
        let (name, folder) = match spec.split_once('=') {
            Some((n, f)) => (n.to_string(), Path::new(f).to_path_buf()),
            None => {
                let f = Path::new(spec).to_path_buf();
                let table = if f.join(TableKind::Metrics.name()).is_dir() {
                    f.join(TableKind::Metrics.name())
                } else {
                    f.clone()
                };
                let named = if table == f { f.parent().unwrap_or(&f) } else { &f };
                let n = named.file_name().map_or(spec.clone(), |n| n.to_string_lossy().into_owned());
                (n, f)
            }
        };
        let table = if folder.join(TableKind::Metrics.name()).is_dir() {
            folder.join(TableKind::Metrics.name())
        } else {
            folder
        };
        if !table.is_dir() {
            return Err(format!(
                "{}: no metrics table (a benchmark run's output folder, or its metrics table)",
                table.display()
            ));
        }
        report.add_run(&name, read(&table)?);
    }
    Ok(report)
}

/// Writes `_report.md` and `_report.json` of `report` into `dir`; returns the Markdown's path.
pub fn write_report(dir: &Path, report: &Report) -> Result<std::path::PathBuf, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    put(dir, "_report.md", report.markdown().as_bytes())?;
    put(dir, "_report.json", (serde_json::to_string_pretty(&report.json()).expect("json") + "\n").as_bytes())?;
    Ok(dir.join("_report.md"))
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
    let batch = crate::domain::metrics::to_batch(&report.rows());
    let mut buf = Vec::new();
    let mut w = ArrowWriter::try_new(&mut buf, batch.schema(), None).map_err(|e| e.to_string())?;
    w.write(&batch).and_then(|_| w.close().map(|_| ())).map_err(|e| e.to_string())?;
    put("_summary.parquet", &buf)?;
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::metrics::Sum;

    fn clip(model: &str, split: &str, sse: f64, n: u64) -> Row {
        let mut scores = Scores { frames: n, ..Default::default() };
        scores.sums[0] = Sum { total: sse, n };
        Row {
            level: Level::Clip,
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
        assert!(md.contains("| Score | baseline | gru | mean predictor |"), "{md}");
        assert!(md.contains("## Split `validation` (0 clips"), "baseline has no validation clips: {md}");
        assert_eq!(r.json()["splits"]["all"]["gru"]["mse_speed_kmh"], json!(1.25));
        let rows = r.rows();
        assert_eq!(rows.last().unwrap().level, Level::Model);
    }

    #[test]
    fn several_runs_make_the_papers_tables() {
        let truthful = |model: &str, split: &str, sse: f64| {
            let mut row = clip(model, split, sse, 2);
            row.scores.truth[0] = crate::domain::metrics::Moments { n: 2, mean: 50.0, m2: 200.0 };
            row
        };
        let (mut a, mut b) = (Report::default(), Report::default());
        a.add(&[truthful("gru", "train", 20.0), truthful("gru", "validation", 40.0)]);
        b.add(&[truthful("gru", "train", 20.0), truthful("gru", "validation", 100.0)]);
        let mut r = Report::default();
        r.add_run("b1_lr1e-3", a);
        r.add_run("b2_lr1e-3", b);
        // The mean (50 km/h) scores 100 (km/h)^2 on the validation frames: skill 1 - 20 / 100.
        assert_eq!(r.skill("b1_lr1e-3/gru", Some("validation"), 0), Some(0.8));
        let md = r.markdown();
        assert!(
            md.contains(
                "## speed_kmh skill\n\n| Run | gru |\n|---|---:|\n| b1_lr1e-3 | 0.800 |\n| b2_lr1e-3 | 0.500 |"
            ),
            "{md}"
        );
        assert_eq!(r.json()["splits"]["validation"]["b2_lr1e-3/gru"]["mean_predictor"]["mse_speed_kmh"], json!(100.0));
    }
}
