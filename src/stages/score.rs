//! `score`: models' predictions against the CAN ground truth of the same frames, the way the
//! paper's tables score them (see [`crate::domain::metrics`]): a `predictions` table (a row per model
//! and frame) and a `metrics` table (a row per model and clip, written at the drive's end; a
//! `parquet_sink` of it adds the per-split and per-model report after the run).
//!
//! ```yaml
//! - id: score
//!   type: score
//!   input: transformer            # frames of clips with labels and every model's columns
//!   models: [baseline, gru, lstm, transformer]  # columns `{model}_speed_kmh`, ...
//!   rel_speed_class_kmh: 2.0      # as the align stage's (the labels' classes)
//! ```
//!
//! A model's columns are `{model}_` followed by each of `speed_kmh`, `yaw_rate_dps`,
//! `lead_present_logit`, `lead_distance_m` and `lead_rel_speed_kmh` (an `infer` stage's
//! `prefix` and `columns`).

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, BooleanArray, Float64Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Float64Type, Schema};
use serde::Deserialize;

use super::StageKind;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::domain::metrics::{PREDICTED, Prediction, Row, Scores, Truth};
use crate::domain::schema::TableKind;
use crate::stage::{
    Counter, DriveCtx, InputSlot, Instance, Issue, Operator, Out, Port, Reason, Report, Stage, StageCounts, WorkerCtx,
};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "score",
    inputs: &[InputSlot::ANY],
    parse,
    keys: super::keys_of::<ScoreSpec>,
    counters: &[&SCORED_CLIPS],
};

/// Clips scored against their labels.
pub static SCORED_CLIPS: Counter = Counter { name: "scored_clips", about: "clips scored against their labels" };

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct ScoreSpec {
    /// The models scored: their columns are `{model}_speed_kmh`, `{model}_yaw_rate_dps`, `{model}_lead_present_logit`, `{model}_lead_distance_m`, `{model}_lead_rel_speed_kmh`.
    models: Vec<String>,
    /// As the align stage's (the labels' classes).
    #[serde(default = "super::align::default_class_kmh")]
    rel_speed_class_kmh: f64,
}

/// Label and key columns the stage reads.
const TRUTH: [&str; 8] = [
    "clip_id",
    "clip_frame",
    "speed_kmh",
    "yaw_rate_dps",
    "lead_present",
    "lead_distance_m",
    "lead_rel_speed_kmh",
    "lead_rel_speed_class",
];

fn parse(node: &Node, ctx: &mut Ctx<'_>, inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: ScoreSpec = stage_config(node, ctx.problems)?;
    let input = inputs.first()?;
    let mut ok = true;
    let mut need = |col: &str, what: &str, numeric: bool, ok: &mut bool| {
        let found = input.schema.field_with_name(col).ok().map(|f| f.data_type().clone());
        let fits = match found {
            None => false,
            Some(t) => !numeric || matches!(t, DataType::Float32 | DataType::Float64),
        };
        if !fits {
            ctx.problems.at(node.pos, format!("input `{}` has no {what} column `{col}`", input.name));
            *ok = false;
        }
    };
    for col in TRUTH {
        need(col, "ground-truth", false, &mut ok);
    }
    for m in &spec.models {
        for attr in PREDICTED {
            need(&format!("{m}_{attr}"), &format!("float prediction (model `{m}`)"), true, &mut ok);
        }
    }
    if spec.models.is_empty() {
        ctx.problems.at(super::pos_of(node, "models"), "`models` names no model to score");
        ok = false;
    }
    if !(super::positive(spec.rel_speed_class_kmh) || spec.rel_speed_class_kmh == 0.0) {
        ctx.problems.at(super::pos_of(node, "rel_speed_class_kmh"), "`rel_speed_class_kmh` must be at least 0");
        ok = false;
    }
    if !ok {
        return None;
    }
    let split = input.schema.field_with_name("split").is_ok();
    Some(Arc::new(Score {
        models: spec.models,
        threshold: spec.rel_speed_class_kmh,
        ports: [
            Port::new("predictions", TableKind::Predictions, crate::domain::schema::predictions_schema(split)),
            Port::new("metrics", TableKind::Metrics, crate::domain::metrics::metrics_schema()),
        ],
    }))
}

/// The validated stage.
#[derive(Debug, Clone)]
pub struct Score {
    models: Vec<String>,
    threshold: f64,
    ports: [Port; 2],
}

impl Stage for Score {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn report(&self, c: &StageCounts<'_>) -> Report {
        let mut r = Report::default();
        let n = c.get(&SCORED_CLIPS);
        r.field(SCORED_CLIPS.name, n);
        r.line(format!("scored:      {n} clips against their labels"));
        r
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(ScoreOp { stage: self.clone(), drives: BTreeMap::new() }))
    }
}

/// Per drive: the scores of each (model, clip), with the clip's split.
type DriveScores = BTreeMap<(usize, String), (Option<String>, Scores)>;

struct ScoreOp {
    stage: Score,
    drives: BTreeMap<u64, DriveScores>,
}

fn floats(b: &RecordBatch, name: &str) -> Float64Array {
    let c = b.column_by_name(name).expect("validated");
    arrow::compute::cast(c, &DataType::Float64).expect("float").as_primitive::<Float64Type>().clone()
}

fn at(a: &Float64Array, i: usize) -> Option<f64> {
    a.is_valid(i).then(|| a.value(i))
}

/// A batch's ground truth and keys, read once for every model scored on it.
struct TruthCols {
    /// speed, yaw rate, lead distance, lead relative speed.
    num: [Float64Array; 4],
    present: BooleanArray,
    class: StringArray,
    clips: StringArray,
    split: Option<StringArray>,
}

impl TruthCols {
    fn of(b: &RecordBatch) -> Result<Self, String> {
        let text = |name: &str| -> Result<StringArray, String> {
            let c = b.column_by_name(name).expect("validated");
            c.as_string_opt::<i32>().cloned().ok_or_else(|| format!("`{name}` is not text"))
        };
        let present = b.column_by_name("lead_present").expect("validated");
        Ok(Self {
            num: ["speed_kmh", "yaw_rate_dps", "lead_distance_m", "lead_rel_speed_kmh"].map(|c| floats(b, c)),
            present: present.as_boolean_opt().cloned().ok_or("`lead_present` is not boolean")?,
            class: text("lead_rel_speed_class")?,
            clips: text("clip_id")?,
            split: b.column_by_name("split").and_then(|c| c.as_string_opt::<i32>()).cloned(),
        })
    }

    fn at(&self, i: usize) -> Truth<'_> {
        let t = &self.num;
        Truth {
            speed_kmh: at(&t[0], i),
            yaw_rate_dps: at(&t[1], i),
            lead_present: self.present.is_valid(i).then(|| self.present.value(i)),
            lead_distance_m: at(&t[2], i),
            lead_rel_speed_kmh: at(&t[3], i),
            lead_rel_speed_class: self.class.is_valid(i).then(|| self.class.value(i)),
        }
    }
}

impl ScoreOp {
    /// The model's rows of the predictions table for `b`, scoring each frame into `scores`.
    fn model_rows(
        &self,
        b: &RecordBatch,
        truth: &TruthCols,
        k: usize,
        scores: &mut DriveScores,
    ) -> Result<RecordBatch, String> {
        let m = &self.stage.models[k];
        let p: Vec<Float64Array> = PREDICTED.iter().map(|a| floats(b, &format!("{m}_{a}"))).collect();
        let threshold = self.stage.threshold;
        let n = b.num_rows();
        for i in 0..n {
            let pred = Prediction {
                speed_kmh: at(&p[0], i),
                yaw_rate_dps: at(&p[1], i),
                lead_present_logit: at(&p[2], i),
                lead_distance_m: at(&p[3], i),
                lead_rel_speed_kmh: at(&p[4], i),
            };
            let key = (k, truth.clips.value(i).to_string());
            let entry = scores
                .entry(key)
                .or_insert_with(|| (truth.split.as_ref().map(|s| s.value(i).to_string()), Scores::default()));
            entry.1.add(&truth.at(i), &pred, threshold);
        }
        let present_pred: BooleanArray = (0..n).map(|i| at(&p[2], i).map(|z| z > 0.0)).collect();
        let class_pred: StringArray =
            (0..n).map(|i| crate::domain::labels::rel_speed_class(at(&p[4], i), threshold)).collect();
        let mut cols: Vec<ArrayRef> = Vec::new();
        if let Some(s) = &truth.split {
            cols.push(Arc::new(s.clone()));
        }
        cols.extend([
            Arc::new(truth.clips.clone()) as ArrayRef,
            b.column_by_name("clip_frame").expect("validated").clone(),
            b.column_by_name("can_time")
                .cloned()
                .unwrap_or_else(|| arrow::array::new_null_array(&crate::can::time_type(), n)),
            Arc::new(StringArray::from(vec![m.as_str(); n])),
            Arc::new(p[0].clone()),
            Arc::new(p[1].clone()),
            Arc::new(present_pred),
            Arc::new(p[2].clone()),
            Arc::new(p[3].clone()),
            Arc::new(p[4].clone()),
            Arc::new(class_pred),
        ]);
        let schema: Arc<Schema> = self.stage.ports[0].schema.clone();
        RecordBatch::try_new(schema, cols).map_err(|e| e.to_string())
    }
}

impl Operator for ScoreOp {
    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, out: &mut Out) {
        if batch.num_rows() == 0 {
            return;
        }
        let mut scores = self.drives.remove(&drive.seq).unwrap_or_default();
        match TruthCols::of(batch) {
            Ok(truth) => {
                for k in 0..self.stage.models.len() {
                    match self.model_rows(batch, &truth, k, &mut scores) {
                        Ok(b) => out.batch(0, b),
                        Err(e) => out.issue(Issue::new(
                            drive,
                            Reason::StageFailed,
                            format!("model `{}`: {e}", self.stage.models[k]),
                        )),
                    }
                }
            }
            Err(e) => {
                out.issue(Issue::new(drive, Reason::StageFailed, format!("{} rows not scored: {e}", batch.num_rows())))
            }
        }
        self.drives.insert(drive.seq, scores);
    }

    fn on_drive_end(&mut self, drive: &DriveCtx, out: &mut Out) {
        let Some(scores) = self.drives.remove(&drive.seq) else { return };
        let rows: Vec<Row> = scores
            .into_iter()
            .map(|((k, clip), (split, scores))| Row {
                level: crate::domain::metrics::Level::Clip,
                model: self.stage.models[k].clone(),
                split,
                drive: Some(drive.id.to_string()),
                clip_id: Some(clip),
                scores,
            })
            .collect();
        out.count(&SCORED_CLIPS, rows.len() as i64);
        out.batch(1, crate::domain::metrics::to_batch(&rows));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::harness::Harness;
    use arrow::array::{Float32Array, UInt32Array};
    use arrow::datatypes::Field;

    fn stage() -> Score {
        Score {
            models: vec!["m".into()],
            threshold: 2.0,
            ports: [
                Port::new("predictions", TableKind::Predictions, crate::domain::schema::predictions_schema(false)),
                Port::new("metrics", TableKind::Metrics, crate::domain::metrics::metrics_schema()),
            ],
        }
    }

    fn frames() -> RecordBatch {
        let mut fields = vec![
            Field::new("clip_id", DataType::Utf8, false),
            Field::new("clip_frame", DataType::UInt32, false),
            Field::new("speed_kmh", DataType::Float64, true),
            Field::new("yaw_rate_dps", DataType::Float64, true),
            Field::new("lead_present", DataType::Boolean, true),
            Field::new("lead_distance_m", DataType::Float64, true),
            Field::new("lead_rel_speed_kmh", DataType::Float64, true),
            Field::new("lead_rel_speed_class", DataType::Utf8, true),
        ];
        fields.extend(PREDICTED.iter().map(|a| Field::new(format!("m_{a}"), DataType::Float32, true)));
        let f = |v: [f64; 3]| Arc::new(Float64Array::from(v.to_vec())) as ArrayRef;
        let g = |v: [f32; 3]| Arc::new(Float32Array::from(v.to_vec())) as ArrayRef;
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(vec!["a", "a", "b"])),
            Arc::new(UInt32Array::from(vec![0, 1, 0])),
            f([10.0, 20.0, 30.0]),
            f([0.0, 0.0, 0.0]),
            Arc::new(BooleanArray::from(vec![Some(true), Some(false), None])),
            Arc::new(Float64Array::from(vec![Some(40.0), None, None])),
            Arc::new(Float64Array::from(vec![Some(-3.0), None, None])),
            Arc::new(StringArray::from(vec![Some("closing"), None, None])),
            g([11.0, 22.0, 30.0]),
            g([1.0, 1.0, 1.0]),
            g([1.0, -1.0, 1.0]),
            g([44.0, 1.0, 1.0]),
            g([-5.0, 0.0, 0.0]),
        ];
        RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).unwrap()
    }

    #[test]
    fn scores_each_clip_and_lists_the_predictions() {
        let mut h = Harness::new(&stage());
        let out = h.drive(&DriveCtx::new(0, "d", "/x"), &[(0, frames())]);
        assert!(out.issues.is_empty(), "{:?}", out.issues);
        let preds = &out.batches.iter().find(|(p, _)| *p == 0).unwrap().1;
        assert_eq!(preds.num_rows(), 3);
        assert!(!preds.column_by_name("lead_present").unwrap().as_boolean().value(1));
        let metrics = &out.batches.iter().find(|(p, _)| *p == 1).unwrap().1;
        let rows = crate::domain::metrics::from_batch(metrics).unwrap();
        assert_eq!(rows.len(), 2);
        let a = &rows[0].scores;
        assert_eq!((rows[0].clip_id.as_deref(), a.frames), (Some("a"), 2));
        assert_eq!(a.sums[0].value(), Some((1.0 + 4.0) / 2.0));
        assert_eq!(a.sums[2].value(), Some(16.0), "distance scored on the lead frame only");
        assert_eq!(a.sums[4].value(), Some(1.0));
        assert_eq!(a.sums[5].value(), Some(1.0), "-5 km/h is closing");
        assert_eq!(rows[1].scores.sums[4].n, 0, "no truth, no score");
    }
}
