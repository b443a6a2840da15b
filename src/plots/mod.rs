//! `dashflow stats`: a dataset's label distributions and, where a benchmark run wrote
//! predictions, ground truth against each model over a few clips, as PNG figures (`plotters`)
//! and as a Markdown report of the same numbers. The distributions are those of the dataset
//! description ([`crate::sinks::describe`]): per split and label, count, mean, std, min, max
//! and fixed-bin histograms over the original frames. Figures follow the paper's: one per label,
//! training against validation, on a linear and a log scale (the share of each split's frames
//! per bin, so splits of different sizes compare). Of a training output (`losses.parquet`), the
//! validation-loss figures of [`losses`].

pub mod losses;

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow::array::{Array, AsArray};
use arrow::datatypes::{Float64Type, UInt32Type};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use plotters::prelude::*;
use serde_json::Value;

use crate::domain::labels::{LABELS, UNITS};

/// Size of every figure, pixels.
pub const FIGURE: (u32, u32) = (1200, 480);

/// Colours of the splits (train, validation, test, others) and of the models (and of the
/// runs and models of [`losses`]).
pub(crate) const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// A tick value without float noise (`0.7`, not `0.7000000000000001`).
fn tick(y: &f64) -> String {
    let s = format!("{y:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s.is_empty() || s == "-" { "0".into() } else { s.to_string() }
}

fn draw_err<E: std::error::Error + Send + Sync>(path: &Path) -> impl Fn(DrawingAreaErrorKind<E>) -> String + '_ {
    move |e| format!("{}: {e}", path.display())
}

/// The splits of a description in the paper's order: train, validation, test, then the rest.
fn splits(desc: &Value) -> Vec<(&str, &Value)> {
    let Some(m) = desc["splits"].as_object() else { return Vec::new() };
    let rank = |s: &str| ["train", "validation", "test"].iter().position(|x| *x == s).unwrap_or(3);
    let mut v: Vec<(&str, &Value)> = m.iter().map(|(k, v)| (k.as_str(), v)).collect();
    v.sort_by_key(|(k, _)| (rank(k), k.to_string()));
    v
}

/// A histogram of a split as (edges, share of the split's frames per bin).
fn shares(stats: &Value) -> Option<(Vec<f64>, Vec<f64>)> {
    let h = &stats["histogram"];
    let edges: Vec<f64> = h["edges"].as_array()?.iter().filter_map(Value::as_f64).collect();
    let counts: Vec<f64> = h["counts"].as_array()?.iter().filter_map(Value::as_f64).collect();
    let n = stats["count"].as_f64().filter(|n| *n > 0.0)?;
    Some((edges, counts.iter().map(|c| c / n).collect()))
}

/// Writes one figure per label into `dir` (created): `<label>.png`. Returns the files.
pub fn label_figures(desc: &Value, dir: &Path) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut out = Vec::new();
    for (label, unit) in LABELS.iter().zip(UNITS) {
        let path = dir.join(format!("{label}.png"));
        let drawn = if *label == "lead_present" {
            lead_figure(desc, &path)?
        } else {
            histogram_figure(desc, label, unit, &path)?
        };
        if drawn {
            out.push(path);
        }
    }
    Ok(out)
}

/// A numeric label: step histograms of every split, linear (left) and log (right). False when
/// no split has the label.
fn histogram_figure(desc: &Value, label: &str, unit: &str, path: &Path) -> Result<bool, String> {
    let series: Vec<(&str, Vec<f64>, Vec<f64>)> =
        splits(desc).into_iter().filter_map(|(s, v)| shares(&v["labels"][label]).map(|(e, f)| (s, e, f))).collect();
    let Some((_, edges, _)) = series.first() else { return empty_figure(label, path) };
    let (x0, x1) = (edges[0], *edges.last().expect("edges"));
    let top = series.iter().flat_map(|s| s.2.iter().copied()).fold(0.0, f64::max).max(1e-6) * 1.1;
    let floor = series.iter().flat_map(|s| s.2.iter().copied()).filter(|f| *f > 0.0).fold(1.0, f64::min) / 2.0;
    let root = BitMapBackend::new(path, FIGURE).into_drawing_area();
    let e = draw_err(path);
    root.fill(&WHITE).map_err(&e)?;
    let (left, right) = root.split_horizontally(FIGURE.0 / 2);
    let steps = |edges: &[f64], f: &[f64], lo: f64| -> Vec<(f64, f64)> {
        let mut pts = vec![(edges[0], lo)];
        for (i, v) in f.iter().enumerate() {
            let v = v.max(lo);
            pts.push((edges[i], v));
            pts.push((edges[i + 1], v));
        }
        pts.push((*edges.last().expect("edges"), lo));
        pts
    };
    let x_desc = format!("{label} ({unit})");
    {
        let mut chart = ChartBuilder::on(&left)
            .caption(format!("{label}: linear"), ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, 0.0..top)
            .map_err(&e)?;
        chart.configure_mesh().x_desc(x_desc.as_str()).y_desc("share of frames").draw().map_err(&e)?;
        for (i, (split, edges, f)) in series.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            chart
                .draw_series(LineSeries::new(steps(edges, f, 0.0), c.stroke_width(2)))
                .map_err(&e)?
                .label(format!("{split} (n={})", desc["splits"][*split]["labels"][label]["count"]))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(&e)?;
    }
    {
        let mut chart = ChartBuilder::on(&right)
            .caption(format!("{label}: log scale"), ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, (floor..top.max(floor * 10.0)).log_scale())
            .map_err(&e)?;
        chart
            .configure_mesh()
            .x_desc(x_desc.as_str())
            .y_desc("share of frames")
            .y_label_formatter(&tick)
            .draw()
            .map_err(&e)?;
        for (i, (_, edges, f)) in series.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            chart.draw_series(LineSeries::new(steps(edges, f, floor), c.stroke_width(2))).map_err(&e)?;
        }
    }
    root.present().map_err(&e)?;
    Ok(true)
}

/// A label no split has a value of: a figure that says so (one figure per label, always).
fn empty_figure(label: &str, path: &Path) -> Result<bool, String> {
    let root = BitMapBackend::new(path, FIGURE).into_drawing_area();
    let e = draw_err(path);
    root.fill(&WHITE).map_err(&e)?;
    let style = ("sans-serif", 24).into_font().color(&BLACK);
    root.draw_text(&format!("{label}: no frame has a value (no split)"), &style, (40, FIGURE.1 as i32 / 2))
        .map_err(&e)?;
    root.present().map_err(&e)?;
    Ok(true)
}

/// Lead present: the share of frames with and without a lead car, per split, linear and log.
fn lead_figure(desc: &Value, path: &Path) -> Result<bool, String> {
    let bars: Vec<(&str, f64, f64)> = splits(desc)
        .into_iter()
        .filter_map(|(s, v)| {
            let l = &v["labels"]["lead_present"];
            let n = l["count"].as_f64().filter(|n| *n > 0.0)?;
            Some((s, l["false"].as_f64()? / n, l["true"].as_f64()? / n))
        })
        .collect();
    if bars.is_empty() {
        return empty_figure("lead_present", path);
    }
    let floor = bars.iter().flat_map(|b| [b.1, b.2]).filter(|f| *f > 0.0).fold(1.0, f64::min) / 2.0;
    let root = BitMapBackend::new(path, FIGURE).into_drawing_area();
    let e = draw_err(path);
    root.fill(&WHITE).map_err(&e)?;
    let (left, right) = root.split_horizontally(FIGURE.0 / 2);
    let k = bars.len() as f64;
    let rect = |i: usize, j: usize, v: f64, lo: f64| {
        // Value j (0 false, 1 true) of split i: a bar inside [j - 0.4, j + 0.4].
        let x = j as f64 - 0.4 + 0.8 * i as f64 / k;
        let c = PALETTE[i % PALETTE.len()];
        Rectangle::new([(x, lo), (x + 0.8 / k, v.max(lo))], c.filled())
    };
    let label_x = |x: &f64| match (x.round() as i64, (x - x.round()).abs() < 1e-6) {
        (0, true) => "no lead car".to_string(),
        (1, true) => "lead car".to_string(),
        _ => String::new(),
    };
    for (area, log) in [(&left, false), (&right, true)] {
        let caption = format!("lead_present: {}", if log { "log scale" } else { "linear" });
        let mut b = ChartBuilder::on(area);
        b.caption(caption, ("sans-serif", 22)).margin(12).x_label_area_size(40).y_label_area_size(60);
        let lo = if log { floor } else { 0.0 };
        let series = bars.iter().enumerate().flat_map(|(i, b)| [rect(i, 0, b.1, lo), rect(i, 1, b.2, lo)]);
        if log {
            let mut chart = b.build_cartesian_2d(-0.5..1.5, (floor..1.0).log_scale()).map_err(&e)?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(5)
                .x_label_formatter(&label_x)
                .y_label_formatter(&tick)
                .y_desc("share of frames")
                .draw()
                .map_err(&e)?;
            chart.draw_series(series).map_err(&e)?;
        } else {
            let mut chart = b.build_cartesian_2d(-0.5..1.5, 0.0..1.0).map_err(&e)?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(5)
                .x_label_formatter(&label_x)
                .y_desc("share of frames")
                .draw()
                .map_err(&e)?;
            for (i, (split, ..)) in bars.iter().enumerate() {
                let c = PALETTE[i % PALETTE.len()];
                let n = &desc["splits"][*split]["labels"]["lead_present"]["count"];
                chart
                    .draw_series(std::iter::once(rect(i, 0, bars[i].1, 0.0)))
                    .map_err(&e)?
                    .label(format!("{split} (n={n})"))
                    .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], c.filled()));
                chart.draw_series(std::iter::once(rect(i, 1, bars[i].2, 0.0))).map_err(&e)?;
            }
            chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(&e)?;
        }
    }
    root.present().map_err(&e)?;
    Ok(true)
}

/// The labels of some clips, frame by frame: clip -> source (`truth` or a model) -> label ->
/// values by clip frame (None: unknown).
pub type ClipSeries = BTreeMap<String, BTreeMap<String, BTreeMap<&'static str, Vec<Option<f64>>>>>;

/// Reads the numeric labels of `clips` (original frames only) from the part files of `table`
/// as source `truth`, or, when `by_model`, per value of its `model` column.
pub fn read_clips(table: &Path, clips: &[String], by_model: bool, into: &mut ClipSeries) -> Result<(), String> {
    let err = |p: &Path, e: &dyn std::fmt::Display| format!("{}: {e}", p.display());
    let numeric: Vec<&'static str> = LABELS.into_iter().filter(|l| *l != "lead_present").collect();
    for (_, _, path) in crate::sinks::describe::parts(table).map_err(|e| err(table, &e))? {
        let file = File::open(&path).map_err(|e| err(&path, &e))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| err(&path, &e))?;
        let schema = builder.schema().clone();
        let cols = ["clip_id", "clip_frame", "augmentation", "model"].into_iter().chain(numeric.iter().copied());
        let wanted: Vec<usize> = cols.filter_map(|c| schema.index_of(c).ok()).collect();
        let mask = ProjectionMask::roots(builder.parquet_schema(), wanted);
        for b in builder.with_projection(mask).build().map_err(|e| err(&path, &e))? {
            let b = b.map_err(|e| err(&path, &e))?;
            let (Some(ids), Some(frames)) = (b.column_by_name("clip_id"), b.column_by_name("clip_frame")) else {
                return Err(format!("{}: no clip_id / clip_frame columns", path.display()));
            };
            let ids = ids.as_string::<i32>();
            let Some(frames) = frames.as_primitive_opt::<UInt32Type>() else {
                return Err(format!("{}: clip_frame is not uint32", path.display()));
            };
            let aug = b.column_by_name("augmentation").map(|c| c.as_string::<i32>().clone());
            let model = b.column_by_name("model").map(|c| c.as_string::<i32>().clone());
            for i in 0..b.num_rows() {
                if ids.is_null(i)
                    || aug.as_ref().is_some_and(|a| a.is_valid(i))
                    || !clips.iter().any(|c| c == ids.value(i))
                {
                    continue;
                }
                let source = match (&model, by_model) {
                    (Some(m), true) => m.value(i).to_string(),
                    _ => "truth".to_string(),
                };
                let per = into.entry(ids.value(i).to_string()).or_default().entry(source).or_default();
                let k = frames.value(i) as usize;
                for label in &numeric {
                    let Some(c) = b.column_by_name(label).and_then(|c| c.as_primitive_opt::<Float64Type>()) else {
                        continue;
                    };
                    let v = per.entry(label).or_default();
                    if v.len() <= k {
                        v.resize(k + 1, None);
                    }
                    v[k] = c.is_valid(i).then(|| c.value(i));
                }
            }
        }
    }
    Ok(())
}

/// The clip ids of a table with predictions (`clip_id` column), validation clips first, at
/// most `n`.
pub fn predicted_clips(predictions: &Path, n: usize) -> Result<Vec<String>, String> {
    let err = |p: &Path, e: &dyn std::fmt::Display| format!("{}: {e}", p.display());
    let mut ids: BTreeMap<(bool, String), ()> = BTreeMap::new();
    for (split, _, path) in crate::sinks::describe::parts(predictions).map_err(|e| err(predictions, &e))? {
        let file = File::open(&path).map_err(|e| err(&path, &e))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| err(&path, &e))?;
        let Ok(idx) = builder.schema().index_of("clip_id") else { continue };
        let mask = ProjectionMask::roots(builder.parquet_schema(), [idx]);
        for b in builder.with_projection(mask).build().map_err(|e| err(&path, &e))? {
            let b = b.map_err(|e| err(&path, &e))?;
            let c = b.column(0).as_string::<i32>();
            for i in (0..b.num_rows()).filter(|&i| c.is_valid(i)) {
                ids.insert((split != "validation", c.value(i).to_string()), ());
            }
        }
    }
    Ok(ids.into_keys().map(|(_, id)| id).take(n).collect())
}

/// One figure per clip (`clip_<id>.png` in `dir`): each numeric label over the clip's frames,
/// ground truth against every model.
pub fn clip_figures(series: &ClipSeries, fps: f64, dir: &Path) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let numeric: Vec<(&str, &str)> =
        LABELS.iter().zip(UNITS).filter(|(l, _)| **l != "lead_present").map(|(l, u)| (*l, u)).collect();
    let mut out = Vec::new();
    for (clip, sources) in series {
        let safe: String =
            clip.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect();
        let path = dir.join(format!("clip_{safe}.png"));
        let e = draw_err(&path);
        let root = BitMapBackend::new(&path, (FIGURE.0, FIGURE.1 * 2)).into_drawing_area();
        root.fill(&WHITE).map_err(&e)?;
        let root =
            root.titled(&format!("clip {clip}: ground truth and predictions"), ("sans-serif", 24)).map_err(&e)?;
        let areas = root.split_evenly((2, 2));
        for (area, (label, unit)) in areas.iter().zip(&numeric) {
            let lines: Vec<(&String, Vec<(f64, f64)>)> = sources
                .iter()
                .filter_map(|(src, labels)| {
                    let v = labels.get(label)?;
                    let pts: Vec<(f64, f64)> =
                        v.iter().enumerate().filter_map(|(k, x)| x.map(|x| (k as f64 / fps, x))).collect();
                    (!pts.is_empty()).then_some((src, pts))
                })
                .collect();
            let xs = lines.iter().flat_map(|l| l.1.iter().map(|p| p.0));
            let x1 = xs.fold(1.0 / fps, f64::max);
            let (mut y0, mut y1) = lines
                .iter()
                .flat_map(|l| l.1.iter().map(|p| p.1))
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| (a.min(y), b.max(y)));
            if !y0.is_finite() {
                (y0, y1) = (0.0, 1.0);
            }
            let pad = ((y1 - y0) * 0.1).max(0.5);
            let mut chart = ChartBuilder::on(area)
                .caption(format!("{label} ({unit})"), ("sans-serif", 20))
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(55)
                .build_cartesian_2d(0.0..x1, (y0 - pad)..(y1 + pad))
                .map_err(&e)?;
            chart.configure_mesh().x_desc("s into the clip").draw().map_err(&e)?;
            for (i, (src, pts)) in lines.iter().enumerate() {
                // Ground truth in black, wider; the models in the palette.
                let c = if *src == "truth" { BLACK } else { PALETTE[i % PALETTE.len()] };
                let w = if *src == "truth" { 3 } else { 2 };
                chart
                    .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(w)))
                    .map_err(&e)?
                    .label(src.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(w)));
            }
            chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(&e)?;
        }
        root.present().map_err(&e)?;
        drop(root);
        out.push(path.clone());
    }
    Ok(out)
}

/// The description as Markdown: per split its size, per label a table of count, mean, std, min
/// and max by split, then the histograms' counts by bin.
pub fn markdown(desc: &Value) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let table = desc["table"].as_str().unwrap_or("dataset");
    let _ = writeln!(s, "# Label statistics: `{table}`\n");
    let _ = writeln!(s, "Over {}.\n", desc["statistics_over"].as_str().unwrap_or("its rows"));
    let sp = splits(desc);
    let _ = writeln!(s, "| split | drives | clips | frames | hours |\n|---|---:|---:|---:|---:|");
    for (name, v) in &sp {
        let hours = v["hours"].as_f64().map_or("-".into(), |h| format!("{h:.3}"));
        let _ = writeln!(s, "| {name} | {} | {} | {} | {hours} |", v["drives"], v["clips"], v["frames"]);
    }
    let num = |v: &Value| v.as_f64().map_or("-".into(), |x| format!("{x:.3}"));
    for (label, unit) in LABELS.iter().zip(UNITS) {
        let _ = writeln!(s, "\n## {label} ({unit})\n");
        if *label == "lead_present" {
            let _ = writeln!(
                s,
                "| split | frames | lead car | no lead car | share with a lead car |\n|---|---:|---:|---:|---:|"
            );
            for (name, v) in &sp {
                let l = &v["labels"][label];
                let share = match (l["true"].as_f64(), l["count"].as_f64()) {
                    (Some(t), Some(n)) if n > 0.0 => format!("{:.3}", t / n),
                    _ => "-".into(),
                };
                let _ = writeln!(s, "| {name} | {} | {} | {} | {share} |", l["count"], l["true"], l["false"]);
            }
            continue;
        }
        let _ = writeln!(s, "| split | count | mean | std | min | max |\n|---|---:|---:|---:|---:|---:|");
        for (name, v) in &sp {
            let l = &v["labels"][label];
            let _ = writeln!(
                s,
                "| {name} | {} | {} | {} | {} | {} |",
                l["count"],
                num(&l["mean"]),
                num(&l["std"]),
                num(&l["min"]),
                num(&l["max"])
            );
        }
        let hists: Vec<(&str, Vec<f64>, Vec<u64>)> = sp
            .iter()
            .filter_map(|(name, v)| {
                let h = &v["labels"][label]["histogram"];
                let edges = h["edges"].as_array()?.iter().filter_map(Value::as_f64).collect();
                let counts = h["counts"].as_array()?.iter().filter_map(Value::as_u64).collect();
                Some((*name, edges, counts))
            })
            .collect();
        let Some((_, edges, _)) = hists.first() else { continue };
        let _ = writeln!(
            s,
            "\nFrames per bin:\n\n| bin | {} |\n|---|{}",
            hists.iter().map(|h| h.0).collect::<Vec<_>>().join(" | "),
            "---:|".repeat(hists.len())
        );
        for i in 0..edges.len().saturating_sub(1) {
            let counts: Vec<String> = hists.iter().map(|h| h.2.get(i).map_or("-".into(), |c| c.to_string())).collect();
            let _ = writeln!(s, "| [{}, {}) | {} |", edges[i], edges[i + 1], counts.join(" | "));
        }
        let outside: Vec<String> = sp
            .iter()
            .map(|(name, v)| {
                let h = &v["labels"][label]["histogram"];
                format!("{name}: {} below, {} above", h["below"], h["above"])
            })
            .collect();
        let _ = writeln!(s, "\nOutside the bins: {}.", outside.join("; "));
    }
    s
}

/// What `dashflow stats` found and wrote.
#[derive(Debug)]
pub struct Stats {
    /// The table described.
    pub table: PathBuf,
    /// Its description (as `_dataset.json` holds it).
    pub description: Value,
    /// The Markdown report.
    pub markdown: String,
    /// The files written (figures and `report.md`), with `plot`.
    pub files: Vec<PathBuf>,
}

/// The label table of `dataset`: `table` under it if given; else its `frames` table, else its
/// `truth` table (a benchmark run's); else `dataset` itself when it holds `split=` or `drive=`
/// folders.
pub fn label_table(dataset: &Path, table: Option<&str>) -> Result<PathBuf, String> {
    if let Some(t) = table {
        let p = dataset.join(t);
        return if p.is_dir() { Ok(p) } else { Err(format!("{}: no such table", p.display())) };
    }
    for t in ["frames", "truth"] {
        if dataset.join(t).is_dir() {
            return Ok(dataset.join(t));
        }
    }
    let partitioned = std::fs::read_dir(dataset)
        .map_err(|e| format!("{}: {e}", dataset.display()))?
        .filter_map(|e| e.ok())
        .any(|e| {
            e.file_name().to_string_lossy().starts_with("split=")
                || e.file_name().to_string_lossy().starts_with("drive=")
        });
    if partitioned {
        Ok(dataset.to_path_buf())
    } else {
        Err(format!(
            "{}: neither a `frames` nor a `truth` table, nor a table's folder (use --table)",
            dataset.display()
        ))
    }
}

/// `dashflow stats`: describes the label table of `dataset` (or, of a training output, its
/// losses: see [`losses`]); with `plot`, writes the label
/// figures, up to `clips` clip figures against `predictions` (default `dataset/predictions`
/// where it exists) and `report.md` there.
pub fn stats(
    dataset: &Path,
    table: Option<&str>,
    plot: Option<&Path>,
    predictions: Option<&Path>,
    clips: usize,
) -> Result<Stats, String> {
    if let Some(file) = losses::losses_file(dataset).filter(|_| table.is_none()) {
        let curves = losses::read(&file)?;
        let (markdown, description) = losses::summary(&curves);
        let mut files = Vec::new();
        if let Some(dir) = plot {
            files = losses::figures(&curves, dir)?;
            let mut with_figures = markdown.clone();
            for f in &files {
                let name = f.file_name().expect("file").to_string_lossy();
                with_figures.push_str(&format!("\n![{name}]({name})\n"));
            }
            let md = dir.join("report.md");
            std::fs::write(&md, with_figures).map_err(|e| format!("{}: {e}", md.display()))?;
            files.push(md);
        }
        return Ok(Stats { table: file, description, markdown, files });
    }
    let table = label_table(dataset, table)?;
    let description = crate::sinks::describe::describe(&table)?;
    if description["splits"].as_object().is_none_or(|m| m.is_empty()) {
        return Err(format!("{}: no part files (split=S/drive=D/*.parquet or drive=D/*.parquet)", table.display()));
    }
    let mut markdown = markdown(&description);
    let mut files = Vec::new();
    if let Some(dir) = plot {
        files = label_figures(&description, dir)?;
        let default = dataset.join("predictions");
        let pred = predictions.map(Path::to_path_buf).or_else(|| default.is_dir().then_some(default));
        if let Some(pred) = pred.filter(|_| clips > 0) {
            let ids = predicted_clips(&pred, clips)?;
            let mut series = ClipSeries::new();
            read_clips(&table, &ids, false, &mut series)?;
            read_clips(&pred, &ids, true, &mut series)?;
            let fps = description["fps"].as_f64().unwrap_or(5.0);
            let figures = clip_figures(&series, fps, dir)?;
            use std::fmt::Write;
            let _ = writeln!(markdown, "\n## Clips against predictions ({})\n", pred.display());
            for f in &figures {
                let name = f.file_name().expect("file").to_string_lossy();
                let _ = writeln!(markdown, "![{name}]({name})");
            }
            files.extend(figures);
        }
        let md = dir.join("report.md");
        let mut with_figures = markdown.clone();
        for f in files.iter().filter(|f| f.file_name().is_some_and(|n| !n.to_string_lossy().starts_with("clip_"))) {
            let name = f.file_name().expect("file").to_string_lossy();
            with_figures.push_str(&format!("\n![{name}]({name})\n"));
        }
        std::fs::write(&md, with_figures).map_err(|e| format!("{}: {e}", md.display()))?;
        files.push(md);
    }
    Ok(Stats { table, description, markdown, files })
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn desc() -> Value {
        let split = |n: u64, first: u64| {
            let mut counts = vec![0u64; 32];
            counts[first as usize] = n / 2;
            counts[first as usize + 1] = n - n / 2;
            json!({"drives": 1, "clips": 2, "frames": n, "hours": 0.1, "labels": {
                "speed_kmh": {"count": n, "mean": 50.0, "std": 2.0, "min": 40.0, "max": 60.0,
                    "histogram": {"edges": (0..=32).map(|i| 5.0 * i as f64).collect::<Vec<_>>(), "counts": counts, "below": 0, "above": 1}},
                "lead_present": {"count": n, "true": n / 4, "false": n - n / 4}}})
        };
        json!({"table": "frames", "statistics_over": "original frames", "splits": {"validation": split(40, 3), "train": split(200, 10)}})
    }

    #[test]
    fn markdown_holds_the_numbers_in_split_order() {
        let md = markdown(&desc());
        assert!(md.find("| train | 1 | 2 | 200 |").unwrap() < md.find("| validation | 1 | 2 | 40 |").unwrap(), "{md}");
        assert!(md.contains("| train | 200 | 50.000 | 2.000 | 40.000 | 60.000 |"), "{md}");
        assert!(md.contains("| [50, 55) | 100 | 0 |"), "{md}");
        assert!(md.contains("| [15, 20) | 0 | 20 |"), "{md}");
        assert!(md.contains("| train | 200 | 50 | 150 | 0.250 |"), "{md}");
        assert!(md.contains("train: 0 below, 1 above"), "{md}");
    }

    #[test]
    fn ticks_lose_float_noise() {
        assert_eq!(tick(&0.7000000000000001), "0.7");
        assert_eq!(tick(&10.0), "10");
        assert_eq!(tick(&0.00001), "0");
    }

    #[test]
    fn shares_are_of_each_splits_frames() {
        let d = desc();
        let (edges, f) = shares(&d["splits"]["validation"]["labels"]["speed_kmh"]).unwrap();
        assert_eq!(edges.len(), 33);
        assert_eq!((f[3], f[4]), (0.5, 0.5));
        assert!(shares(&json!({"count": 0})).is_none());
    }
}
