//! Dataset statistics, as parts that add up: one drive's contribution (gathered by each table
//! as the drive's rows pass on their way to its files, [`Kind::add`], and kept in its manifest
//! entry; [`drive_stats`] applies the same arithmetic to committed partitions), merged over the
//! drives of the output by the engine's differential dataflow (`engine::stats`), which retracts
//! a redone or removed drive's old part and adds its new one. Keys are (table, group, label):
//! - label statistics of every table with label columns, per split (`group` = the split, or
//!   `all`), over original frames (augmented copies are not described, as in `_dataset.json`):
//!   count, sum, mean and squared deviations (for the std), min, max and the fixed-bin histogram; `lead_present` counts
//!   its true values as `sum`;
//! - coverage (`coverage` tables): `video_s`, `can_s`, `both_s` per drive and over `all`;
//! - event counts per event type (`events` tables), `group` = `all`.
//!
//! Sums, means and squared deviations are kept as `f64` bits so a part is `Ord` and `Hash` (what a differential collection
//! holds); nothing here knows timely.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, Float64Array, ListArray, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Float64Type, Schema};
use arrow::record_batch::RecordBatch;
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::{Deserialize, Serialize};

use crate::domain::labels::{LABELS, histogram_bins};

/// What a statistic is of.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct Key {
    /// The table.
    pub table: String,
    /// The split (`all` when the table has none), or the drive for per-drive coverage.
    pub group: String,
    /// The label, coverage measure or event type.
    pub label: String,
}

/// Statistics that add up over drives.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct Part {
    /// Values.
    pub count: u64,
    /// Sum (`f64` bits).
    pub sum: u64,
    /// Mean (`f64` bits).
    pub mean: u64,
    /// Sum of squared deviations from the mean (`f64` bits): merged by Chan's formula, which
    /// stays exact where the values hardly vary (the naive sum of squares cancels there).
    pub m2: u64,
    /// Smallest value (`f64` bits; +inf when none).
    pub min: u64,
    /// Largest value (`f64` bits; -inf when none).
    pub max: u64,
    /// Histogram counts (empty where the key has no bins).
    pub hist: Vec<u64>,
    /// Values below the first bin and above the last.
    pub outside: (u64, u64),
}

impl Part {
    /// No values yet, with `bins` histogram bins.
    pub fn empty(bins: usize) -> Self {
        Self {
            count: 0,
            sum: 0f64.to_bits(),
            mean: 0f64.to_bits(),
            m2: 0f64.to_bits(),
            min: f64::INFINITY.to_bits(),
            max: f64::NEG_INFINITY.to_bits(),
            hist: vec![0; bins],
            outside: (0, 0),
        }
    }

    /// Adds a value; `bins` is the key's (first edge, width, bins), if it has a histogram.
    pub fn add(&mut self, x: f64, bins: Option<(f64, f64, usize)>) {
        self.count += 1;
        self.sum = (f64::from_bits(self.sum) + x).to_bits();
        // Welford.
        let mean = f64::from_bits(self.mean);
        let delta = x - mean;
        let mean = mean + delta / self.count as f64;
        self.mean = mean.to_bits();
        self.m2 = (f64::from_bits(self.m2) + delta * (x - mean)).to_bits();
        self.min = f64::from_bits(self.min).min(x).to_bits();
        self.max = f64::from_bits(self.max).max(x).to_bits();
        if let Some((lo, w, n)) = bins {
            let k = ((x - lo) / w).floor();
            if k < 0.0 {
                self.outside.0 += 1;
            } else if k >= n as f64 {
                self.outside.1 += 1;
            } else {
                self.hist[k as usize] += 1;
            }
        }
    }

    /// Adds another part (of the same key) into this one.
    pub fn merge(&mut self, o: &Part) {
        if o.count > 0 {
            // Chan et al.'s pairwise combination of means and squared deviations.
            let (na, nb) = (self.count as f64, o.count as f64);
            let (ma, mb) = (f64::from_bits(self.mean), f64::from_bits(o.mean));
            let n = na + nb;
            let delta = mb - ma;
            self.mean = (ma + delta * nb / n).to_bits();
            self.m2 = (f64::from_bits(self.m2) + f64::from_bits(o.m2) + delta * delta * na * nb / n).to_bits();
        }
        self.count += o.count;
        self.sum = (f64::from_bits(self.sum) + f64::from_bits(o.sum)).to_bits();
        self.min = f64::from_bits(self.min).min(f64::from_bits(o.min)).to_bits();
        self.max = f64::from_bits(self.max).max(f64::from_bits(o.max)).to_bits();
        if self.hist.len() < o.hist.len() {
            self.hist.resize(o.hist.len(), 0);
        }
        for (a, b) in self.hist.iter_mut().zip(&o.hist) {
            *a += b;
        }
        self.outside = (self.outside.0 + o.outside.0, self.outside.1 + o.outside.1);
    }

    /// The population standard deviation (over `count`, numpy's default); NaN without values.
    pub fn population_std(&self) -> f64 {
        if self.count == 0 { f64::NAN } else { (f64::from_bits(self.m2) / self.count as f64).max(0.0).sqrt() }
    }

    /// Mean, sample standard deviation, min and max (NaN where undefined).
    pub fn moments(&self) -> (f64, f64, f64, f64) {
        let n = self.count as f64;
        let mean = if self.count > 0 { f64::from_bits(self.mean) } else { f64::NAN };
        let var = if self.count > 1 { (f64::from_bits(self.m2) / (n - 1.0)).max(0.0) } else { f64::NAN };
        let finite = |v: f64| if v.is_finite() { v } else { f64::NAN };
        (mean, var.sqrt(), finite(f64::from_bits(self.min)), finite(f64::from_bits(self.max)))
    }
}

/// The value of `name=value` in a path component.
fn level<'a>(component: &'a str, name: &str) -> Option<&'a str> {
    component.strip_prefix(name)?.strip_prefix('=')
}

/// One drive's statistics, from the partitions `parts` (folders relative to `out`, as the
/// manifest lists them) of every table of the output.
pub fn drive_stats(out: &Path, drive: &str, parts: &[String]) -> Result<Vec<(Key, Part)>, String> {
    let mut acc: std::collections::BTreeMap<Key, Part> = std::collections::BTreeMap::new();
    for part in parts {
        let comps: Vec<&str> = part.split('/').collect();
        if comps.iter().any(|c| c.starts_with('.')) {
            continue;
        }
        let table = comps[0].to_string();
        let group = comps.iter().find_map(|c| level(c, "split")).unwrap_or("all").to_string();
        let dir = out.join(part);
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .map_err(|e| format!("{}: {e}", dir.display()))?
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
            .collect();
        files.sort();
        for f in files {
            add_file(&f, &table, &group, drive, &mut acc).map_err(|e| format!("{}: {e}", f.display()))?;
        }
    }
    Ok(acc.into_iter().collect())
}

fn add_file(
    path: &Path,
    table: &str,
    group: &str,
    drive: &str,
    acc: &mut std::collections::BTreeMap<Key, Part>,
) -> Result<(), String> {
    let builder = ParquetRecordBatchReaderBuilder::try_new(File::open(path).map_err(|e| e.to_string())?)
        .map_err(|e| e.to_string())?;
    let schema = builder.schema().clone();
    let Some(kind) = Kind::of(&schema) else { return Ok(()) };
    let idx: Vec<usize> = kind.columns(&schema).iter().filter_map(|c| schema.index_of(c).ok()).collect();
    let mask = ProjectionMask::roots(builder.parquet_schema(), idx);
    for b in builder.with_projection(mask).build().map_err(|e| e.to_string())? {
        let b = b.map_err(|e| e.to_string())?;
        kind.add(&b, table, group, drive, acc);
    }
    Ok(())
}

/// What statistics a table gives, by its columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// A `coverage` table: video, CAN and both seconds per drive.
    Coverage,
    /// An `events` table: counts per event type.
    Events,
    /// A table with label columns: label statistics per split, of original frames.
    Labels,
}

const COVERAGE: [&str; 3] = ["video_s", "can_s", "both_s"];

impl Kind {
    /// The statistics a table of `schema` gives, if any.
    pub fn of(schema: &Schema) -> Option<Kind> {
        let has = |c: &str| schema.index_of(c).is_ok();
        if COVERAGE.iter().all(|c| has(c)) {
            Some(Kind::Coverage)
        } else if has("event") && has("duration_s") {
            Some(Kind::Events)
        } else if LABELS.iter().any(|l| has(l)) {
            Some(Kind::Labels)
        } else {
            None
        }
    }

    /// The columns they are computed from.
    fn columns(self, schema: &Schema) -> Vec<&'static str> {
        match self {
            Kind::Coverage => COVERAGE.to_vec(),
            Kind::Events => vec!["event"],
            Kind::Labels => {
                LABELS.iter().copied().chain(["augmentation"]).filter(|c| schema.index_of(c).is_ok()).collect()
            }
        }
    }

    /// Adds the statistics of a batch of `drive`'s rows of `table` (`group`: its split, or
    /// `all`) into `acc`: the same whether the batch is read back from a committed file or
    /// seen on its way to the sink.
    pub fn add(
        self,
        b: &RecordBatch,
        table: &str,
        group: &str,
        drive: &str,
        acc: &mut std::collections::BTreeMap<Key, Part>,
    ) {
        let key = |group: &str, label: &str| Key { table: table.into(), group: group.into(), label: label.into() };
        match self {
            Kind::Coverage => {
                for c in COVERAGE {
                    let Some(col) = b.column_by_name(c).and_then(|c| c.as_primitive_opt::<Float64Type>()) else {
                        continue;
                    };
                    for i in (0..b.num_rows()).filter(|&i| col.is_valid(i)) {
                        for g in [drive, "all"] {
                            acc.entry(key(g, c)).or_insert_with(|| Part::empty(0)).add(col.value(i), None);
                        }
                    }
                }
            }
            Kind::Events => {
                let Some(col) = b.column_by_name("event").and_then(|c| c.as_string_opt::<i32>()) else { return };
                for i in (0..b.num_rows()).filter(|&i| col.is_valid(i)) {
                    acc.entry(key("all", col.value(i))).or_insert_with(|| Part::empty(0)).add(1.0, None);
                }
            }
            Kind::Labels => {
                let aug = b.column_by_name("augmentation").and_then(|c| c.as_string_opt::<i32>()).cloned();
                let original = |i: usize| aug.as_ref().is_none_or(|a| a.is_null(i));
                for label in LABELS {
                    let Some(c) =
                        b.column_by_name(label).and_then(|col| crate::domain::labels::label_values(label, col))
                    else {
                        continue;
                    };
                    let bins = (label != "lead_present").then(|| histogram_bins(label));
                    let p = acc.entry(key(group, label)).or_insert_with(|| Part::empty(bins.map_or(0, |b| b.2)));
                    for i in (0..b.num_rows()).filter(|&i| original(i) && c.is_valid(i)) {
                        p.add(c.value(i), bins);
                    }
                }
            }
        }
    }
}

/// The statistics table's schema.
pub fn schema() -> Arc<Schema> {
    let list = |t: DataType| DataType::List(Arc::new(Field::new("item", t, false)));
    Arc::new(Schema::new(vec![
        Field::new("table", DataType::Utf8, false),
        Field::new("group", DataType::Utf8, false),
        Field::new("label", DataType::Utf8, false),
        Field::new("count", DataType::UInt64, false),
        Field::new("sum", DataType::Float64, false),
        Field::new("mean", DataType::Float64, true),
        Field::new("std", DataType::Float64, true),
        Field::new("min", DataType::Float64, true),
        Field::new("max", DataType::Float64, true),
        Field::new("histogram_edges", list(DataType::Float64), false),
        Field::new("histogram_counts", list(DataType::UInt64), false),
        Field::new("below", DataType::UInt64, false),
        Field::new("above", DataType::UInt64, false),
    ]))
}

/// The statistics as one record batch, in key order.
pub fn batch(rows: &[(Key, Part)]) -> RecordBatch {
    let strings =
        |f: fn(&Key) -> &str| -> ArrayRef { Arc::new(StringArray::from_iter_values(rows.iter().map(|(k, _)| f(k)))) };
    let m: Vec<(f64, f64, f64, f64)> = rows.iter().map(|(_, p)| p.moments()).collect();
    let floats = |f: fn(&(f64, f64, f64, f64)) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter(m.iter().map(|v| Some(f(v)).filter(|x| !x.is_nan()))))
    };
    let edges: ListArray = ListArray::from_iter_primitive::<Float64Type, _, _>(rows.iter().map(|(k, p)| {
        let (lo, w, n) = histogram_bins(&k.label);
        let n = if p.hist.is_empty() { 0 } else { n };
        Some((0..=n).filter(|_| n > 0).map(move |i| Some(lo + w * i as f64)).collect::<Vec<_>>())
    }));
    let counts: ListArray = ListArray::from_iter_primitive::<arrow::datatypes::UInt64Type, _, _>(
        rows.iter().map(|(_, p)| Some(p.hist.iter().map(|c| Some(*c)).collect::<Vec<_>>())),
    );
    let s = schema();
    let edges = edges.with_field_nonnull();
    let counts = counts.with_field_nonnull();
    let cols: Vec<ArrayRef> = vec![
        strings(|k| &k.table),
        strings(|k| &k.group),
        strings(|k| &k.label),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|(_, p)| p.count))),
        Arc::new(Float64Array::from_iter_values(rows.iter().map(|(_, p)| f64::from_bits(p.sum)))),
        floats(|v| v.0),
        floats(|v| v.1),
        floats(|v| v.2),
        floats(|v| v.3),
        Arc::new(edges),
        Arc::new(counts),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|(_, p)| p.outside.0))),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|(_, p)| p.outside.1))),
    ];
    RecordBatch::try_new(s, cols).expect("stats schema")
}

/// A list array whose item field is non-nullable, as the schema says.
trait NonNullItems {
    fn with_field_nonnull(self) -> ListArray;
}

impl NonNullItems for ListArray {
    fn with_field_nonnull(self) -> ListArray {
        let (field, offsets, values, nulls) = self.into_parts();
        let field = Arc::new(Field::new("item", field.data_type().clone(), false));
        ListArray::new(field, offsets, values, nulls)
    }
}

/// The statistics folder under the output.
pub const DIR: &str = "_stats";

/// Writes `OUT/_stats/stats.parquet` (replacing it with a rename) and `stats.json`.
pub fn write(out: &Path, rows: &[(Key, Part)]) -> Result<PathBuf, String> {
    let dir = out.join(DIR);
    let err = |p: &Path, e: &dyn std::fmt::Display| format!("{}: {e}", p.display());
    std::fs::create_dir_all(&dir).map_err(|e| err(&dir, &e))?;
    let path = dir.join("stats.parquet");
    let tmp = dir.join(format!(".stats.parquet.tmp-{}", std::process::id()));
    let b = batch(rows);
    let f = File::create(&tmp).map_err(|e| err(&tmp, &e))?;
    let mut w = parquet::arrow::ArrowWriter::try_new(f, b.schema(), None).map_err(|e| err(&tmp, &e))?;
    w.write(&b).map_err(|e| err(&tmp, &e))?;
    w.close().map_err(|e| err(&tmp, &e))?;
    std::fs::rename(&tmp, &path).map_err(|e| err(&path, &e))?;
    let json: Vec<serde_json::Value> = rows
        .iter()
        .map(|(k, p)| {
            let (mean, std, min, max) = p.moments();
            let num = |v: f64| if v.is_nan() { serde_json::Value::Null } else { serde_json::json!(v) };
            serde_json::json!({
                "table": k.table, "group": k.group, "label": k.label, "count": p.count,
                "sum": f64::from_bits(p.sum), "mean": num(mean), "std": num(std), "min": num(min), "max": num(max),
                "histogram_counts": p.hist, "below": p.outside.0, "above": p.outside.1,
            })
        })
        .collect();
    let jpath = dir.join("stats.json");
    std::fs::write(&jpath, serde_json::to_string_pretty(&json).expect("json") + "\n").map_err(|e| err(&jpath, &e))?;
    Ok(path)
}

/// The statistics of each table as its dataset description holds them under
/// `statistics_by_differences`: per group and label the count, mean, std, min and max.
pub fn by_differences(rows: &[(Key, Part)]) -> std::collections::BTreeMap<String, serde_json::Value> {
    let mut by_table: std::collections::BTreeMap<String, serde_json::Map<String, serde_json::Value>> =
        std::collections::BTreeMap::new();
    for (k, p) in rows {
        let (mean, std, min, max) = p.moments();
        let num = |v: f64| if v.is_nan() { serde_json::Value::Null } else { serde_json::json!(v) };
        let group = by_table
            .entry(k.table.clone())
            .or_default()
            .entry(k.group.clone())
            .or_insert_with(|| serde_json::json!({}));
        group[&k.label] =
            serde_json::json!({"count": p.count, "mean": num(mean), "std": num(std), "min": num(min), "max": num(max)});
    }
    by_table.into_iter().map(|(t, m)| (t, serde_json::Value::Object(m))).collect()
}

/// Adds the statistics of each table of `by_table` ([`by_differences`]) to its dataset
/// description (`<table>/_dataset.json` under `out`, where a sink wrote one) under
/// `statistics_by_differences`. Returns the descriptions updated.
pub fn annotate_descriptions(
    out: &Path,
    by_table: std::collections::BTreeMap<String, serde_json::Value>,
) -> Result<Vec<PathBuf>, String> {
    let mut updated = Vec::new();
    for (table, stats) in by_table {
        let path = out.join(&table).join("_dataset.json");
        let Ok(text) = std::fs::read_to_string(&path) else { continue };
        let mut v: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        v["statistics_by_differences"] = stats;
        let tmp = out.join(&table).join(format!("._dataset.json.tmp-{}", std::process::id()));
        std::fs::write(&tmp, serde_json::to_string_pretty(&v).expect("json") + "\n")
            .map_err(|e| format!("{}: {e}", tmp.display()))?;
        std::fs::rename(&tmp, &path).map_err(|e| format!("{}: {e}", path.display()))?;
        updated.push(path);
    }
    Ok(updated)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_parquet(path: &Path, cols: Vec<(&str, ArrayRef)>) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        let b = RecordBatch::try_from_iter(cols).unwrap();
        let mut w = parquet::arrow::ArrowWriter::try_new(File::create(path).unwrap(), b.schema(), None).unwrap();
        w.write(&b).unwrap();
        w.close().unwrap();
    }

    // `infer` writes Float32 outputs; one named like a label (`speed_kmh`) and sent to a
    // `parquet_sink` panicked in the drive's commit (`as_primitive::<Float64Type>`), on every
    // run. A Float32 label is described as one; a non-boolean `lead_present` is not that label.
    #[test]
    fn float32_columns_named_like_labels_are_described_not_a_panic() {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path();
        let f32s = |v: Vec<Option<f32>>| -> ArrayRef { Arc::new(arrow::array::Float32Array::from(v)) };
        write_parquet(
            &out.join("predictions/drive=d/part-00000.parquet"),
            vec![("speed_kmh", f32s(vec![Some(10.0), Some(30.0), None])), ("lead_present", f32s(vec![Some(0.9); 3]))],
        );
        let parts = drive_stats(out, "d", &["predictions/drive=d".into()]).unwrap();
        let labels: Vec<&str> = parts.iter().map(|(k, _)| k.label.as_str()).collect();
        assert_eq!(labels, ["speed_kmh"]);
        assert_eq!(parts[0].1.count, 2);
        assert_eq!(parts[0].1.moments().0, 20.0);
        let d = crate::sinks::describe::describe(&out.join("predictions")).unwrap();
        assert!(d.to_string().contains("speed_kmh"), "{d}");
    }

    #[test]
    fn a_drive_part_holds_labels_of_original_frames_coverage_and_event_counts() {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path();
        let f64s = |v: Vec<Option<f64>>| -> ArrayRef { Arc::new(Float64Array::from(v)) };
        let strs = |v: Vec<Option<&str>>| -> ArrayRef { Arc::new(StringArray::from(v)) };
        write_parquet(
            &out.join("frames/split=train/drive=d/part-00000.parquet"),
            vec![
                ("speed_kmh", f64s(vec![Some(10.0), Some(20.0), None, Some(99.0)])),
                (
                    "lead_present",
                    Arc::new(arrow::array::BooleanArray::from(vec![Some(true), Some(false), Some(true), Some(true)])),
                ),
                ("augmentation", strs(vec![None, None, None, Some("flip")])),
            ],
        );
        write_parquet(
            &out.join("coverage/drive=d/part-00000.parquet"),
            vec![
                ("video_s", f64s(vec![Some(60.0)])),
                ("can_s", f64s(vec![Some(58.0)])),
                ("both_s", f64s(vec![Some(57.5)])),
            ],
        );
        write_parquet(
            &out.join("events/drive=d/part-00000.parquet"),
            vec![
                ("event", strs(vec![Some("stop"), Some("left_turn"), Some("stop")])),
                ("duration_s", f64s(vec![Some(3.0), Some(4.0), Some(5.0)])),
            ],
        );
        let parts: Vec<String> = ["coverage/drive=d", "events/drive=d", "frames/split=train/drive=d"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let got = drive_stats(out, "d", &parts).unwrap();
        let get = |t: &str, g: &str, l: &str| {
            got.iter()
                .find(|(k, _)| (k.table.as_str(), k.group.as_str(), k.label.as_str()) == (t, g, l))
                .map(|(_, p)| p)
        };
        let speed = get("frames", "train", "speed_kmh").unwrap();
        assert_eq!((speed.count, speed.moments().0), (2, 15.0), "the flipped copy is not described");
        assert_eq!(speed.hist[2] + speed.hist[4], 2);
        let lead = get("frames", "train", "lead_present").unwrap();
        assert_eq!((lead.count, f64::from_bits(lead.sum)), (3, 2.0));
        assert_eq!(f64::from_bits(get("coverage", "d", "both_s").unwrap().sum), 57.5);
        assert_eq!(get("coverage", "all", "video_s").unwrap().count, 1);
        assert_eq!(get("events", "all", "stop").unwrap().count, 2);
        assert_eq!(get("events", "all", "left_turn").unwrap().count, 1);
        std::fs::write(out.join("frames/_dataset.json"), "{\"table\": \"frames\"}").unwrap();
        assert_eq!(annotate_descriptions(out, by_differences(&got)).unwrap().len(), 1);
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("frames/_dataset.json")).unwrap()).unwrap();
        assert_eq!(v["statistics_by_differences"]["train"]["speed_kmh"]["count"], 2);
        assert_eq!(v["table"], "frames");
    }

    #[test]
    fn parts_merge_to_what_one_part_of_all_values_is() {
        let bins = Some(histogram_bins("speed_kmh"));
        let xs = [0.0, 3.5, 80.2, 161.0, -1.0, 42.0];
        let mut whole = Part::empty(32);
        for x in xs {
            whole.add(x, bins);
        }
        let (mut a, mut b) = (Part::empty(32), Part::empty(32));
        for (i, x) in xs.iter().enumerate() {
            if i % 2 == 0 { a.add(*x, bins) } else { b.add(*x, bins) }
        }
        a.merge(&b);
        assert_eq!(a.count, whole.count);
        assert_eq!(a.hist, whole.hist);
        assert_eq!(a.outside, (1, 1));
        let (m1, s1, lo, hi) = a.moments();
        let (m2, s2, _, _) = whole.moments();
        assert!((m1 - m2).abs() < 1e-12 && (s1 - s2).abs() < 1e-9);
        assert_eq!((lo, hi), (-1.0, 161.0));
        let rows = vec![(Key { table: "t".into(), group: "all".into(), label: "speed_kmh".into() }, a)];
        let b = batch(&rows);
        assert_eq!(b.num_rows(), 1);
        assert_eq!(b.column_by_name("histogram_edges").unwrap().as_list::<i32>().value(0).len(), 33);
    }
}
