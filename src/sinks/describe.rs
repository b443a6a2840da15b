//! The description of a written dataset table (`<table>/_dataset.json`): its frame rate, frame
//! shape and encoding, the labels with their units, and per split the drives, clips (and
//! augmented copies), frames, hours and per-label statistics (count, mean, std, min, max and a
//! histogram with fixed bins, as the paper's figures show them). Computed from the committed
//! files themselves, reading only the label and clip columns, so it describes what a reader
//! sees, whichever runs wrote which drives. Statistics are over the original frames; augmented
//! copies are counted, not described (a flip's yaw histogram is the mirror of its origin's).

use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow::array::{Array, AsArray};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::{Value, json};

use crate::domain::labels::{LABELS, UNITS};

use crate::domain::labels::histogram_bins as bins;

/// Running statistics of one numeric label: the dataset statistics' own [`crate::domain::stats::Part`]
/// (count, mean and squared deviations by Chan's formula, min, max, the fixed-bin histogram),
/// so the description and `_stats` agree to the bit.
#[derive(Debug, Clone)]
struct Moments(crate::domain::stats::Part);

impl Moments {
    fn new(label: &str) -> Self {
        Self(crate::domain::stats::Part::empty(bins(label).2))
    }

    fn add(&mut self, label: &str, x: f64) {
        self.0.add(x, Some(bins(label)));
    }

    fn json(&self, label: &str) -> Value {
        let (lo, w, n) = bins(label);
        let (mean, std, min, max) = self.0.moments();
        let num = |v: f64| if v.is_finite() { json!(v) } else { Value::Null };
        json!({
            "count": self.0.count,
            "mean": num(mean),
            "std": num(std),
            "min": num(min),
            "max": num(max),
            "histogram": {
                "edges": (0..=n).map(|i| lo + w * i as f64).collect::<Vec<_>>(),
                "counts": self.0.hist,
                "below": self.0.outside.0,
                "above": self.0.outside.1,
            },
        })
    }
}

/// One split's figures.
#[derive(Debug, Default)]
struct SplitStats {
    drives: BTreeSet<String>,
    clips: BTreeSet<String>,
    augmented: BTreeMap<String, BTreeSet<String>>,
    frames: u64,
    numeric: BTreeMap<&'static str, Moments>,
    lead: (u64, u64),
}

/// The part files of a table with their split and drive (`split=S/drive=D/part-*.parquet`, or
/// `drive=D/...` with split `all`).
pub(crate) fn parts(table: &Path) -> std::io::Result<Vec<(String, String, PathBuf)>> {
    if table.join("_delta_log").is_dir() {
        return delta_parts(table);
    }
    let value = |p: &Path, key: &str| {
        let name = p.file_name()?.to_string_lossy().into_owned();
        name.strip_prefix(&format!("{key}=")).map(String::from)
    };
    let mut out = Vec::new();
    let mut walk = |split: &str, dir: &Path| -> std::io::Result<()> {
        for d in std::fs::read_dir(dir)?.filter_map(|e| e.ok()).map(|e| e.path()) {
            let Some(drive) = value(&d, "drive") else { continue };
            for f in std::fs::read_dir(&d)?.filter_map(|e| e.ok()).map(|e| e.path()) {
                if f.extension().is_some_and(|e| e == "parquet") {
                    out.push((split.to_string(), drive.clone(), f));
                }
            }
        }
        Ok(())
    };
    walk("all", table)?;
    for s in std::fs::read_dir(table)?.filter_map(|e| e.ok()).map(|e| e.path()) {
        if let Some(split) = value(&s, "split") {
            walk(&split, &s)?;
        }
    }
    out.sort();
    Ok(out)
}

/// [`parts`] of a Delta table in a local folder: the files its last version names (its folder
/// also holds replaced ones).
fn delta_parts(table: &Path) -> std::io::Result<Vec<(String, String, PathBuf)>> {
    let (files, _) = crate::run::delta::open(&table.to_string_lossy())
        .and_then(|t| t.active())
        .map_err(|e| std::io::Error::other(e.to_string()))?;
    let mut out: Vec<(String, String, PathBuf)> = files
        .into_iter()
        .map(|(path, values)| {
            let split = values.get("split").cloned().unwrap_or_else(|| "all".into());
            let drive = crate::run::drive::partition_value(values.get("drive").map_or("", String::as_str));
            (split, drive, table.join(path))
        })
        .collect();
    out.sort();
    Ok(out)
}

/// Describes the table at `table` (a folder of the output).
// long: one pass over the table's partitions accumulating per split, then the JSON built from
// the accumulators in the order `_dataset.json` lists them.
pub fn describe(table: &Path) -> Result<Value, String> {
    let err = |p: &Path, e: &dyn std::fmt::Display| format!("{}: {e}", p.display());
    let mut splits: BTreeMap<String, SplitStats> = BTreeMap::new();
    let mut fps: Option<String> = None;
    let mut frame: Value = Value::Null;
    for (split, drive, path) in parts(table).map_err(|e| err(table, &e))? {
        let file = File::open(&path).map_err(|e| err(&path, &e))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| err(&path, &e))?;
        let schema = builder.schema().clone();
        if fps.is_none() {
            fps = schema.metadata().get("dashflow.fps").cloned();
        }
        if frame.is_null() {
            for name in ["pixels", "image"] {
                if let Ok(f) = schema.field_with_name(name) {
                    let md = f.metadata();
                    let shape: Value =
                        md.get("dashflow.shape").and_then(|s| serde_json::from_str(s).ok()).unwrap_or_default();
                    let encoding = md.get("dashflow.pixel_format").or(md.get("dashflow.image_format"));
                    frame = json!({"column": name, "shape": shape, "encoding": encoding});
                }
            }
        }
        let wanted: Vec<usize> =
            ["clip_id", "augmentation"].iter().chain(LABELS.iter()).filter_map(|c| schema.index_of(c).ok()).collect();
        let mask = ProjectionMask::roots(builder.parquet_schema(), wanted);
        let s = splits.entry(split).or_default();
        s.drives.insert(drive);
        for b in builder.with_projection(mask).build().map_err(|e| err(&path, &e))? {
            let b = b.map_err(|e| err(&path, &e))?;
            let aug = b.column_by_name("augmentation").map(|c| c.as_string::<i32>().clone());
            let ids = b.column_by_name("clip_id").map(|c| c.as_string::<i32>().clone());
            let original: Vec<bool> = (0..b.num_rows()).map(|i| aug.as_ref().is_none_or(|a| a.is_null(i))).collect();
            for (i, &orig) in original.iter().enumerate() {
                let id = ids.as_ref().map(|c| c.value(i).to_string());
                match (orig, id) {
                    (true, Some(id)) => {
                        s.clips.insert(id);
                    }
                    (false, Some(id)) => {
                        let kind = aug.as_ref().expect("augmented").value(i).to_string();
                        s.augmented.entry(kind).or_default().insert(id);
                    }
                    _ => {}
                }
            }
            s.frames += original.iter().filter(|o| **o).count() as u64;
            for label in LABELS {
                let Some(c) = b.column_by_name(label).and_then(|col| crate::domain::labels::label_values(label, col))
                else {
                    continue;
                };
                if label == "lead_present" {
                    for i in (0..b.num_rows()).filter(|&i| original[i] && c.is_valid(i)) {
                        if c.value(i) > 0.5 { s.lead.0 += 1 } else { s.lead.1 += 1 }
                    }
                    continue;
                }
                let m = s.numeric.entry(label).or_insert_with(|| Moments::new(label));
                for i in (0..b.num_rows()).filter(|&i| original[i] && c.is_valid(i)) {
                    m.add(label, c.value(i));
                }
            }
        }
    }
    let fps_value: Option<f64> = fps.as_deref().and_then(|f| f.parse().ok());
    let split_json: BTreeMap<&str, Value> = splits
        .iter()
        .map(|(name, s)| {
            let mut labels = serde_json::Map::new();
            for label in LABELS {
                if label == "lead_present" {
                    labels.insert(
                        label.into(),
                        json!({"count": s.lead.0 + s.lead.1, "true": s.lead.0, "false": s.lead.1}),
                    );
                } else if let Some(m) = s.numeric.get(label) {
                    labels.insert(label.into(), m.json(label));
                }
            }
            let hours = fps_value.map(|f| s.frames as f64 / f / 3600.0);
            let aug: BTreeMap<&str, usize> = s.augmented.iter().map(|(k, v)| (k.as_str(), v.len())).collect();
            let v = json!({
                "drives": s.drives.len(),
                "clips": s.clips.len(),
                "augmented_clips": aug,
                "frames": s.frames,
                "hours": hours,
                "labels": labels,
            });
            (name.as_str(), v)
        })
        .collect();
    Ok(json!({
        "table": table.file_name().map(|n| n.to_string_lossy().into_owned()),
        "fps": fps_value,
        "frame": frame,
        "labels": LABELS.iter().zip(UNITS).map(|(l, u)| json!({"name": l, "unit": u})).collect::<Vec<_>>(),
        "statistics_over": "original frames (augmented copies are counted in augmented_clips)",
        "splits": split_json,
    }))
}

/// Writes `describe(table)` to `table/_dataset.json` (atomically); returns the path.
pub fn write(table: &Path) -> Result<PathBuf, String> {
    let v = describe(table)?;
    let path = table.join("_dataset.json");
    let tmp = table.join(format!("._dataset.json.tmp-{}", std::process::id()));
    let text = serde_json::to_string_pretty(&v).expect("json") + "\n";
    std::fs::write(&tmp, text).map_err(|e| format!("{}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, &path).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moments_and_bins() {
        let mut m = Moments::new("speed_kmh");
        for x in [0.0, 4.9, 5.0, 200.0, -1.0] {
            m.add("speed_kmh", x);
        }
        let j = m.json("speed_kmh");
        assert_eq!(j["count"], 5);
        assert_eq!(j["histogram"]["counts"][0], 2);
        assert_eq!(j["histogram"]["counts"][1], 1);
        assert_eq!((j["histogram"]["below"].clone(), j["histogram"]["above"].clone()), (json!(1), json!(1)));
        assert_eq!(j["min"], -1.0);
        assert!((j["mean"].as_f64().unwrap() - 41.78).abs() < 1e-9);
    }
}
