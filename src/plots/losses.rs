//! `dashflow stats` of a training output (what `scripts/models/train.py` writes: `losses.parquet`, a
//! row per run, model, epoch, split and attribute): the paper's validation-loss figures, one per
//! attribute with a line per run and model over the epochs (training loss dashed), and a
//! Markdown table of each model's last epoch.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::{Float64Type, Int32Type};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use plotters::prelude::*;
use serde_json::{Value, json};

/// The losses' table file of a training output folder, or the file itself.
pub fn losses_file(path: &Path) -> Option<PathBuf> {
    if path.is_file() && path.extension().is_some_and(|e| e == "parquet") {
        return Some(path.to_path_buf());
    }
    let f = path.join("losses.parquet");
    f.is_file().then_some(f)
}

/// (attribute, split) -> `run/model` -> (epoch, loss) in epoch order.
pub type Curves = BTreeMap<(String, String), BTreeMap<String, Vec<(i32, f64)>>>;

/// Reads the curves of a losses table.
pub fn read(path: &Path) -> Result<Curves, String> {
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let file = File::open(path).map_err(|e| err(&e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file).and_then(|b| b.build()).map_err(|e| err(&e))?;
    let mut curves = Curves::new();
    for batch in reader {
        add_batch(&batch.map_err(|e| err(&e))?, &mut curves).map_err(|e| err(&e))?;
    }
    for lines in curves.values_mut() {
        for pts in lines.values_mut() {
            pts.sort_by_key(|p| p.0);
        }
    }
    Ok(curves)
}

fn add_batch(b: &RecordBatch, curves: &mut Curves) -> Result<(), String> {
    let col = |name: &str| b.column_by_name(name).ok_or_else(|| format!("no column `{name}` (not a losses table)"));
    let text = |name: &str| col(name)?.as_string_opt::<i32>().cloned().ok_or_else(|| format!("`{name}` is not text"));
    let (run, model, split, attribute) = (text("run")?, text("model")?, text("split")?, text("attribute")?);
    let epoch = col("epoch")?.as_primitive_opt::<Int32Type>().cloned().ok_or("`epoch` is not int32")?;
    let loss = col("loss")?.as_primitive_opt::<Float64Type>().cloned().ok_or("`loss` is not double")?;
    for i in (0..b.num_rows()).filter(|&i| loss.is_valid(i)) {
        curves
            .entry((attribute.value(i).to_string(), split.value(i).to_string()))
            .or_default()
            .entry(format!("{}/{}", run.value(i), model.value(i)))
            .or_default()
            .push((epoch.value(i), loss.value(i)));
    }
    Ok(())
}

/// The loss's name and unit of an attribute.
fn unit(attribute: &str) -> &'static str {
    match attribute {
        "speed_kmh" | "lead_rel_speed_kmh" => "MSE (km/h)²",
        "yaw_rate_dps" => "MSE (deg/s)²",
        "lead_distance_m" => "MSE m²",
        "lead_present" => "binary cross-entropy",
        _ => "loss",
    }
}

/// One figure per attribute (`loss_<attribute>.png` in `dir`): the validation loss of every
/// run and model by epoch, the training loss dashed, on a log scale.
pub fn figures(curves: &Curves, dir: &Path) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut attributes: Vec<&String> = curves.keys().map(|(a, _)| a).collect();
    attributes.dedup();
    let mut out = Vec::new();
    for attribute in attributes {
        let path = dir.join(format!("loss_{attribute}.png"));
        figure(curves, attribute, &path)?;
        out.push(path);
    }
    Ok(out)
}

fn figure(curves: &Curves, attribute: &str, path: &Path) -> Result<(), String> {
    let e = |x: &dyn std::fmt::Display| format!("{}: {x}", path.display());
    let get = |split: &str| curves.get(&(attribute.to_string(), split.to_string()));
    let all = || ["validation", "train"].into_iter().filter_map(get).flat_map(|l| l.values().flatten());
    let x1 = all().map(|p| p.0).max().unwrap_or(1).max(2) as f64;
    let (lo, hi) =
        all().map(|p| p.1).filter(|v| *v > 0.0).fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
    let (lo, hi) = if lo.is_finite() { (lo * 0.8, hi * 1.25) } else { (1e-3, 1.0) };
    let root = BitMapBackend::new(path, (crate::plots::FIGURE.0, crate::plots::FIGURE.1 + 120)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("{attribute}: validation loss per epoch (training dashed)"), ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(1.0..x1, (lo..hi).log_scale())
        .map_err(|x| e(&x))?;
    chart.configure_mesh().x_desc("epoch").y_desc(unit(attribute)).draw().map_err(|x| e(&x))?;
    let models: Vec<&String> = get("validation").map(|l| l.keys().collect()).unwrap_or_default();
    for (i, model) in models.iter().enumerate() {
        let c = crate::plots::PALETTE[i % crate::plots::PALETTE.len()];
        let pts = |split: &str| -> Vec<(f64, f64)> {
            get(split)
                .and_then(|l| l.get(*model))
                .map_or(Vec::new(), |p| p.iter().map(|&(x, y)| (x as f64, y.max(lo))).collect())
        };
        chart
            .draw_series(LineSeries::new(pts("validation"), c.stroke_width(2)))
            .map_err(|x| e(&x))?
            .label(model.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        let train = pts("train");
        for w in train.windows(2) {
            // Dashed: every other segment's first half.
            let mid = ((w[0].0 + w[1].0) / 2.0, (w[0].1 * w[1].1).sqrt());
            chart.draw_series(LineSeries::new([w[0], mid], c.mix(0.6).stroke_width(1))).map_err(|x| e(&x))?;
        }
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(|x| e(&x))?;
    root.present().map_err(|x| e(&x))?;
    Ok(())
}

/// Each model's last epoch per attribute, as Markdown, and the same as JSON.
pub fn summary(curves: &Curves) -> (String, Value) {
    use std::fmt::Write;
    let mut md =
        String::from("# Training losses\n\nLast epoch of each run and model: validation loss (training loss).\n");
    let mut doc = serde_json::Map::new();
    let mut attributes: Vec<&String> = curves.keys().map(|(a, _)| a).collect();
    attributes.dedup();
    for attribute in attributes {
        let _ = write!(
            md,
            "\n## {attribute}, {}\n\n| Model | Epochs | Validation | Training |\n|---|---:|---:|---:|\n",
            unit(attribute)
        );
        let get = |split: &str| curves.get(&(attribute.clone(), split.to_string()));
        let mut by_model = serde_json::Map::new();
        for (model, pts) in get("validation").into_iter().flatten() {
            let last = pts.last().copied();
            let train = get("train").and_then(|l| l.get(model)).and_then(|p| p.last().copied());
            let f = |p: Option<(i32, f64)>| p.map_or("–".to_string(), |p| format!("{:.4}", p.1));
            let _ = writeln!(md, "| {model} | {} | {} | {} |", last.map_or(0, |p| p.0), f(last), f(train));
            by_model.insert(
                model.clone(),
                json!({"epochs": last.map(|p| p.0), "validation": last.map(|p| p.1), "train": train.map(|p| p.1)}),
            );
        }
        doc.insert(attribute.clone(), Value::Object(by_model));
    }
    (md, Value::Object(doc))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_losses_table_becomes_curves_figures_and_a_summary() {
        use arrow::array::{Float64Array, Int32Array, StringArray};
        use arrow::datatypes::{DataType, Field, Schema};
        use std::sync::Arc;
        let dir = tempfile::tempdir().unwrap();
        let schema = Arc::new(Schema::new(vec![
            Field::new("run", DataType::Utf8, false),
            Field::new("model", DataType::Utf8, false),
            Field::new("epoch", DataType::Int32, false),
            Field::new("split", DataType::Utf8, false),
            Field::new("attribute", DataType::Utf8, false),
            Field::new("loss", DataType::Float64, true),
        ]));
        let s = |v: Vec<&str>| Arc::new(StringArray::from(v)) as arrow::array::ArrayRef;
        let batch = RecordBatch::try_new(
            schema,
            vec![
                s(vec!["r"; 4]),
                s(vec!["gru"; 4]),
                Arc::new(Int32Array::from(vec![2, 1, 1, 2])),
                s(vec!["validation", "validation", "train", "train"]),
                s(vec!["speed_kmh"; 4]),
                Arc::new(Float64Array::from(vec![Some(50.0), Some(100.0), Some(120.0), None])),
            ],
        )
        .unwrap();
        let path = dir.path().join("losses.parquet");
        let mut w = parquet::arrow::ArrowWriter::try_new(File::create(&path).unwrap(), batch.schema(), None).unwrap();
        w.write(&batch).unwrap();
        w.close().unwrap();
        assert_eq!(losses_file(dir.path()), Some(path.clone()));
        let curves = read(&path).unwrap();
        let v = &curves[&("speed_kmh".to_string(), "validation".to_string())]["r/gru"];
        assert_eq!(v, &vec![(1, 100.0), (2, 50.0)], "in epoch order");
        let files = figures(&curves, &dir.path().join("fig")).unwrap();
        assert!(files[0].ends_with("loss_speed_kmh.png") && std::fs::metadata(&files[0]).unwrap().len() > 1000);
        let (md, doc) = summary(&curves);
        assert!(md.contains("| r/gru | 2 | 50.0000 | 120.0000 |"), "{md}");
        assert_eq!(doc["speed_kmh"]["r/gru"]["validation"], json!(50.0));
    }
}
