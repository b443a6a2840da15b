//! The paper's scores of a model against CAN ground truth, in one place for the `score` stage
//! (per clip, while the run goes) and the benchmark report (per split and per model, after it):
//! mean squared error of speed (km/h), yaw rate (deg/s), lead distance (m) and lead relative
//! speed (km/h), the last two only where a lead car is present (the paper scored lead
//! distance against the radar's 252 m "no lead" value, which swamped its table), and the
//! accuracy of lead present (a logit above 0 is "present") and of the relative-speed class
//! (closing / steady / opening, as the dataset's labels). No timely, no configuration.

use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};

/// Whether a score is an error or a hit rate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Mean squared error: the sum of squared errors over the frames scored.
    Mse,
    /// Accuracy: the frames right over the frames scored.
    Accuracy,
}

/// One score.
#[derive(Debug, Clone, Copy)]
pub struct Metric {
    /// The label it scores.
    pub label: &'static str,
    /// Error or hit rate.
    pub kind: Kind,
    /// Its column in the metrics table (`n_<label>` holds the frames scored).
    pub column: &'static str,
    /// Its row in the report.
    pub title: &'static str,
}

/// Every score, in the report's order.
pub const METRICS: [Metric; 6] = [
    Metric { label: "speed_kmh", kind: Kind::Mse, column: "mse_speed_kmh", title: "Speed MSE (km/h)²" },
    Metric { label: "yaw_rate_dps", kind: Kind::Mse, column: "mse_yaw_rate_dps", title: "Yaw rate MSE (deg/s)²" },
    Metric {
        label: "lead_distance_m",
        kind: Kind::Mse,
        column: "mse_lead_distance_m",
        title: "Lead distance MSE m², lead present",
    },
    Metric {
        label: "lead_rel_speed_kmh",
        kind: Kind::Mse,
        column: "mse_lead_rel_speed_kmh",
        title: "Lead relative speed MSE (km/h)², lead present",
    },
    Metric {
        label: "lead_present",
        kind: Kind::Accuracy,
        column: "accuracy_lead_present",
        title: "Lead present accuracy",
    },
    Metric {
        label: "lead_rel_speed_class",
        kind: Kind::Accuracy,
        column: "accuracy_rel_speed_class",
        title: "Relative speed class accuracy",
    },
];

/// The prediction columns a model's outputs give, by attribute (`{prefix}{attribute}`).
pub const PREDICTED: [&str; 5] =
    ["speed_kmh", "yaw_rate_dps", "lead_present_logit", "lead_distance_m", "lead_rel_speed_kmh"];

/// Sums of one score: squared errors (or hits) and frames scored.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Sum {
    /// Sum of squared errors, or of hits.
    pub total: f64,
    /// Frames scored.
    pub n: u64,
}

impl Sum {
    /// The score: `total / n`, or `None` when nothing was scored.
    pub fn value(self) -> Option<f64> {
        (self.n > 0).then(|| self.total / self.n as f64)
    }
}

/// Count, mean and sum of squared deviations of a label over the frames a score was computed
/// on, merged with Chan's formula (a naive sum of squares loses the digits of large labels).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Moments {
    /// Frames.
    pub n: u64,
    /// Mean.
    pub mean: f64,
    /// Sum of squared deviations from the mean.
    pub m2: f64,
}

impl Moments {
    /// Adds one value.
    pub fn add(&mut self, x: f64) {
        self.n += 1;
        let d = x - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d * (x - self.mean);
    }

    /// Adds another's values.
    pub fn merge(&mut self, o: &Moments) {
        if o.n == 0 {
            return;
        }
        let n = self.n + o.n;
        let d = o.mean - self.mean;
        self.m2 += o.m2 + d * d * self.n as f64 * o.n as f64 / n as f64;
        self.mean += d * o.n as f64 / n as f64;
        self.n = n;
    }

    /// The mean squared error of predicting `c` for every frame; `None` without frames.
    pub fn mse_about(&self, c: f64) -> Option<f64> {
        (self.n > 0).then(|| (self.m2 + self.n as f64 * (self.mean - c) * (self.mean - c)) / self.n as f64)
    }
}

/// The regression metrics' positions in [`METRICS`] (and in [`Scores::truth`]'s order).
pub const REGRESSIONS: [usize; 4] = [0, 1, 2, 3];

/// The relative-speed classes, in [`Scores::classes`]' order after lead present.
pub const CLASSES: [&str; 3] = ["closing", "steady", "opening"];

/// All scores of one clip (or split, or model) and its frame count.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Scores {
    /// Frames seen.
    pub frames: u64,
    /// Per metric, in [`METRICS`] order.
    pub sums: [Sum; 6],
    /// The labels of the frames each regression was scored on, in [`REGRESSIONS`] order: what
    /// the mean predictor is scored from.
    pub truth: [Moments; 4],
    /// Frames scored with lead present true, then with each class of [`CLASSES`]: what the
    /// majority class is scored from.
    pub classes: [u64; 4],
}

/// A frame's ground truth.
#[derive(Debug, Clone, Copy, Default)]
pub struct Truth<'a> {
    /// Speed, km/h.
    pub speed_kmh: Option<f64>,
    /// Yaw rate, deg/s.
    pub yaw_rate_dps: Option<f64>,
    /// Lead car present.
    pub lead_present: Option<bool>,
    /// Lead distance, m.
    pub lead_distance_m: Option<f64>,
    /// Lead relative speed, km/h.
    pub lead_rel_speed_kmh: Option<f64>,
    /// Relative-speed class.
    pub lead_rel_speed_class: Option<&'a str>,
}

/// A frame's prediction (all from one model).
#[derive(Debug, Clone, Copy, Default)]
pub struct Prediction {
    /// Speed, km/h.
    pub speed_kmh: Option<f64>,
    /// Yaw rate, deg/s.
    pub yaw_rate_dps: Option<f64>,
    /// Lead present, as a logit.
    pub lead_present_logit: Option<f64>,
    /// Lead distance, m.
    pub lead_distance_m: Option<f64>,
    /// Lead relative speed, km/h.
    pub lead_rel_speed_kmh: Option<f64>,
}

impl Scores {
    /// Scores one frame; `threshold` is the relative-speed class threshold (km/h).
    pub fn add(&mut self, t: &Truth<'_>, p: &Prediction, threshold: f64) {
        fn sq(s: &mut Sum, m: &mut Moments, l: Option<f64>, p: Option<f64>) {
            if let (Some(l), Some(p)) = (l, p) {
                s.total += (p - l) * (p - l);
                s.n += 1;
                m.add(l);
            }
        }
        fn hit(s: &mut Sum, right: Option<bool>) {
            if let Some(r) = right {
                s.total += r as u8 as f64;
                s.n += 1;
            }
        }
        self.frames += 1;
        let lead = t.lead_present == Some(true);
        let [s0, s1, s2, s3, s4, s5] = &mut self.sums;
        let [m0, m1, m2, m3] = &mut self.truth;
        sq(s0, m0, t.speed_kmh, p.speed_kmh);
        sq(s1, m1, t.yaw_rate_dps, p.yaw_rate_dps);
        sq(s2, m2, t.lead_distance_m.filter(|_| lead), p.lead_distance_m);
        sq(s3, m3, t.lead_rel_speed_kmh.filter(|_| lead), p.lead_rel_speed_kmh);
        let present = t.lead_present.zip(p.lead_present_logit);
        hit(s4, present.map(|(l, z)| l == (z > 0.0)));
        self.classes[0] += u64::from(present.is_some_and(|(l, _)| l));
        let class = crate::domain::labels::rel_speed_class(p.lead_rel_speed_kmh, threshold);
        let scored = t.lead_rel_speed_class.zip(class);
        hit(s5, scored.map(|(l, c)| l == c));
        if let Some(k) = scored.and_then(|(l, _)| CLASSES.iter().position(|c| *c == l)) {
            self.classes[1 + k] += 1;
        }
    }

    /// Adds another's sums.
    pub fn merge(&mut self, o: &Scores) {
        self.frames += o.frames;
        for (a, b) in self.sums.iter_mut().zip(&o.sums) {
            a.total += b.total;
            a.n += b.n;
        }
        for (a, b) in self.truth.iter_mut().zip(&o.truth) {
            a.merge(b);
        }
        for (a, b) in self.classes.iter_mut().zip(&o.classes) {
            *a += b;
        }
    }
}

/// The reference a model must beat: a constant prediction of the training split's label means,
/// and its majority class for lead present and for the relative-speed class.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeanPredictor {
    /// Per regression, in [`REGRESSIONS`] order, the mean predicted (`None`: never seen).
    pub means: [Option<f64>; 4],
    /// Whether lead present is predicted true.
    pub present: bool,
    /// The relative-speed class predicted, an index into [`CLASSES`].
    pub class: usize,
}

impl MeanPredictor {
    /// The mean predictor of the training frames scored in `s`.
    pub fn of(s: &Scores) -> Self {
        let present = 2 * s.classes[0] > s.sums[4].n;
        let class = (0..3).max_by_key(|&k| (s.classes[1 + k], k == 1)).unwrap_or(1);
        Self { means: s.truth.map(|m| (m.n > 0).then_some(m.mean)), present, class }
    }

    /// Its scores on the frames of `on`, in [`METRICS`] order.
    pub fn scores(&self, on: &Scores) -> [Option<f64>; 6] {
        let mut out = [None; 6];
        for (k, m) in on.truth.iter().enumerate() {
            out[REGRESSIONS[k]] = self.means[k].and_then(|c| m.mse_about(c));
        }
        let n = on.sums[4].n;
        let right = if self.present { on.classes[0] } else { n.saturating_sub(on.classes[0]) };
        out[4] = (n > 0).then(|| right as f64 / n as f64);
        let n = on.sums[5].n;
        out[5] = (n > 0).then(|| on.classes[1 + self.class] as f64 / n as f64);
        out
    }

    /// Skill of a model's regression scores against this predictor on the same frames:
    /// 1 - MSE / MSE of the mean predictor, per regression (`None` where either is unknown or
    /// the reference is exact).
    pub fn skill(&self, model: &Scores) -> [Option<f64>; 4] {
        let reference = self.scores(model);
        REGRESSIONS.map(|k| {
            let r = reference[k].filter(|r| *r > 0.0)?;
            Some(1.0 - model.sums[k].value()? / r)
        })
    }
}

/// What a row of the metrics table scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Level {
    /// One clip.
    Clip,
    /// A model over one split.
    Split,
    /// A model over everything.
    Model,
}

impl Level {
    /// Every level.
    pub const ALL: [Level; 3] = [Level::Clip, Level::Split, Level::Model];

    /// Its name in the table's `level` column.
    pub fn name(self) -> &'static str {
        match self {
            Level::Clip => "clip",
            Level::Split => "split",
            Level::Model => "model",
        }
    }

    /// The level of a name in the `level` column.
    pub fn named(name: &str) -> Option<Level> {
        Level::ALL.into_iter().find(|l| l.name() == name)
    }
}

/// A row of the metrics table: what it scores, and the scores.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// What it scores.
    pub level: Level,
    /// The model.
    pub model: String,
    /// The split (none for a model row, or a table without splits).
    pub split: Option<String>,
    /// The drive (clip rows).
    pub drive: Option<String>,
    /// The clip (clip rows).
    pub clip_id: Option<String>,
    /// The scores.
    pub scores: Scores,
}

/// Schema of the metrics table: a row per model and clip (what the `score` stage writes),
/// per model and split, and per model (the report's `_summary.parquet`).
pub fn metrics_schema() -> SchemaRef {
    let mut fields = vec![
        Field::new("level", DataType::Utf8, false),
        Field::new("model", DataType::Utf8, false),
        Field::new("split", DataType::Utf8, true),
        Field::new("drive", DataType::Utf8, true),
        Field::new("clip_id", DataType::Utf8, true),
        Field::new("frames", DataType::UInt64, false),
    ];
    for m in METRICS {
        fields.push(Field::new(m.column, DataType::Float64, true));
        fields.push(Field::new(format!("n_{}", m.label), DataType::UInt64, false));
    }
    for k in REGRESSIONS {
        fields.push(Field::new(format!("label_mean_{}", METRICS[k].label), DataType::Float64, true));
        fields.push(Field::new(format!("label_m2_{}", METRICS[k].label), DataType::Float64, true));
    }
    for c in TRUTH_COUNTS {
        fields.push(Field::new(c, DataType::UInt64, false));
    }
    Arc::new(Schema::new(fields))
}

/// The count columns of [`Scores::classes`].
const TRUTH_COUNTS: [&str; 4] = ["n_lead_present_true", "n_class_closing", "n_class_steady", "n_class_opening"];

/// Rows as a batch of [`metrics_schema`].
pub fn to_batch(rows: &[Row]) -> RecordBatch {
    let text = |f: &dyn Fn(&Row) -> Option<&str>| Arc::new(rows.iter().map(f).collect::<StringArray>()) as ArrayRef;
    let mut cols: Vec<ArrayRef> = vec![
        text(&|r| Some(r.level.name())),
        text(&|r| Some(&r.model)),
        text(&|r| r.split.as_deref()),
        text(&|r| r.drive.as_deref()),
        text(&|r| r.clip_id.as_deref()),
        Arc::new(rows.iter().map(|r| r.scores.frames).collect::<UInt64Array>()),
    ];
    for k in 0..METRICS.len() {
        cols.push(Arc::new(rows.iter().map(|r| r.scores.sums[k].value()).collect::<Float64Array>()));
        cols.push(Arc::new(rows.iter().map(|r| r.scores.sums[k].n).collect::<UInt64Array>()));
    }
    for k in 0..REGRESSIONS.len() {
        let m = |r: &Row| r.scores.truth[k];
        cols.push(Arc::new(rows.iter().map(|r| (m(r).n > 0).then_some(m(r).mean)).collect::<Float64Array>()));
        cols.push(Arc::new(rows.iter().map(|r| (m(r).n > 0).then_some(m(r).m2)).collect::<Float64Array>()));
    }
    for k in 0..TRUTH_COUNTS.len() {
        cols.push(Arc::new(rows.iter().map(|r| r.scores.classes[k]).collect::<UInt64Array>()));
    }
    RecordBatch::try_new(metrics_schema(), cols).expect("metrics schema")
}

/// The rows of a batch of [`metrics_schema`] (sums rebuilt as score x frames scored).
pub fn from_batch(b: &RecordBatch) -> Result<Vec<Row>, String> {
    use arrow::array::{Array, AsArray};
    use arrow::datatypes::{Float64Type, UInt64Type};
    let col = |name: &str| b.column_by_name(name).ok_or_else(|| format!("metrics table has no `{name}`"));
    let text = |name: &str| -> Result<StringArray, String> {
        Ok(col(name)?.as_string_opt::<i32>().ok_or(format!("`{name}` is not text"))?.clone())
    };
    let (level, model, split, drive, clip) =
        (text("level")?, text("model")?, text("split")?, text("drive")?, text("clip_id")?);
    let frames = col("frames")?.as_primitive_opt::<UInt64Type>().ok_or("`frames` is not uint64")?.clone();
    let opt = |a: &StringArray, i: usize| a.is_valid(i).then(|| a.value(i).to_string());
    let mut values = Vec::new();
    for m in METRICS {
        let v =
            col(m.column)?.as_primitive_opt::<Float64Type>().ok_or(format!("`{}` is not double", m.column))?.clone();
        let n =
            col(&format!("n_{}", m.label))?.as_primitive_opt::<UInt64Type>().ok_or("counts are not uint64")?.clone();
        values.push((v, n));
    }
    // The label moments and counts: absent from tables written before the mean predictor.
    let floats = |name: String| b.column_by_name(&name).and_then(|c| c.as_primitive_opt::<Float64Type>().cloned());
    let moments: Vec<_> = REGRESSIONS
        .iter()
        .map(|&k| {
            (floats(format!("label_mean_{}", METRICS[k].label)), floats(format!("label_m2_{}", METRICS[k].label)))
        })
        .collect();
    let counts: Vec<_> = TRUTH_COUNTS
        .iter()
        .map(|c| b.column_by_name(c).and_then(|c| c.as_primitive_opt::<UInt64Type>().cloned()))
        .collect();
    (0..b.num_rows())
        .map(|i| {
            let mut scores = Scores { frames: frames.value(i), ..Default::default() };
            for (k, (v, n)) in values.iter().enumerate() {
                let n = n.value(i);
                scores.sums[k] = Sum { total: if v.is_valid(i) { v.value(i) * n as f64 } else { 0.0 }, n };
            }
            for (k, (mean, m2)) in moments.iter().enumerate() {
                if let (Some(mean), Some(m2)) = (mean, m2)
                    && mean.is_valid(i)
                    && m2.is_valid(i)
                {
                    let n = scores.sums[REGRESSIONS[k]].n;
                    scores.truth[k] = Moments { n, mean: mean.value(i), m2: m2.value(i) };
                }
            }
            for (k, c) in counts.iter().enumerate() {
                scores.classes[k] = c.as_ref().map_or(0, |c| c.value(i));
            }
            let level = Level::named(level.value(i)).ok_or_else(|| format!("unknown level `{}`", level.value(i)))?;
            Ok(Row {
                level,
                model: model.value(i).to_string(),
                split: opt(&split, i),
                drive: opt(&drive, i),
                clip_id: opt(&clip, i),
                scores,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scores_follow_the_paper_with_lead_scores_only_where_a_lead_is_present() {
        let mut s = Scores::default();
        let with_lead = Truth {
            speed_kmh: Some(50.0),
            yaw_rate_dps: Some(1.0),
            lead_present: Some(true),
            lead_distance_m: Some(30.0),
            lead_rel_speed_kmh: Some(-5.0),
            lead_rel_speed_class: Some("closing"),
        };
        let p = Prediction {
            speed_kmh: Some(52.0),
            yaw_rate_dps: Some(0.0),
            lead_present_logit: Some(0.3),
            lead_distance_m: Some(33.0),
            lead_rel_speed_kmh: Some(0.0),
        };
        s.add(&with_lead, &p, 2.0);
        let no_lead = Truth {
            lead_present: Some(false),
            lead_distance_m: None,
            lead_rel_speed_kmh: None,
            lead_rel_speed_class: None,
            ..with_lead
        };
        s.add(&no_lead, &p, 2.0);
        assert_eq!(s.frames, 2);
        assert_eq!(s.sums[0], Sum { total: 8.0, n: 2 });
        assert_eq!(s.sums[2], Sum { total: 9.0, n: 1 }, "lead distance only where a lead is present");
        assert_eq!(s.sums[4], Sum { total: 1.0, n: 2 }, "logit 0.3 is present: right once, wrong once");
        assert_eq!(s.sums[5], Sum { total: 0.0, n: 1 }, "0 km/h is steady, truth closing");
        assert_eq!(s.sums[0].value(), Some(4.0));
    }

    #[test]
    fn the_mean_predictor_is_scored_on_the_models_frames() {
        let t = |v: f64, present: bool, class: Option<&'static str>| Truth {
            speed_kmh: Some(v),
            yaw_rate_dps: Some(0.0),
            lead_present: Some(present),
            lead_distance_m: present.then_some(20.0),
            lead_rel_speed_kmh: present.then_some(-5.0),
            lead_rel_speed_class: class,
        };
        let p = Prediction {
            speed_kmh: Some(12.0),
            lead_present_logit: Some(1.0),
            lead_rel_speed_kmh: Some(0.0),
            ..Default::default()
        };
        let (mut train, mut val) = (Scores::default(), Scores::default());
        for v in [10.0, 20.0, 30.0] {
            train.add(&t(v, false, None), &p, 2.0);
        }
        train.add(&t(40.0, true, Some("closing")), &p, 2.0);
        val.add(&t(25.0, false, None), &p, 2.0);
        val.add(&t(35.0, true, Some("closing")), &p, 2.0);
        let mean = MeanPredictor::of(&train);
        assert_eq!(mean.means[0], Some(25.0));
        assert!(!mean.present, "3 of 4 training frames without a lead car");
        assert_eq!(CLASSES[mean.class], "closing");
        let s = mean.scores(&val);
        assert_eq!(s[0], Some((0.0 + 100.0) / 2.0));
        assert_eq!((s[4], s[5]), (Some(0.5), Some(1.0)));
        // The model predicts 12 km/h: MSE (13^2 + 23^2) / 2 = 349 against the mean's 50.
        assert_eq!(mean.skill(&val)[0], Some(1.0 - 349.0 / 50.0));
        // Merged in parts, the moments are the whole's.
        let mut halves = Scores::default();
        halves.merge(&train);
        halves.merge(&val);
        let mut whole = Moments::default();
        [10.0, 20.0, 30.0, 40.0, 25.0, 35.0].into_iter().for_each(|x| whole.add(x));
        assert!((halves.truth[0].m2 - whole.m2).abs() < 1e-9 && halves.truth[0].mean == whole.mean);
    }

    #[test]
    fn large_labels_keep_their_digits() {
        let (mut a, mut b) = (Moments::default(), Moments::default());
        for k in 0..1000 {
            a.add(1.6e12 + (k % 2) as f64);
            b.add(1.6e12 + (k % 2) as f64);
        }
        a.merge(&b);
        assert!((a.mse_about(a.mean).unwrap() - 0.25).abs() < 1e-6, "{a:?}");
    }

    #[test]
    fn rows_survive_a_batch() {
        let mut scores = Scores::default();
        scores.add(
            &Truth { speed_kmh: Some(1.0), ..Default::default() },
            &Prediction { speed_kmh: Some(4.0), ..Default::default() },
            2.0,
        );
        let rows = vec![Row {
            level: Level::Clip,
            model: "m".into(),
            split: Some("train".into()),
            drive: Some("d".into()),
            clip_id: Some("c".into()),
            scores,
        }];
        assert_eq!(from_batch(&to_batch(&rows)).unwrap(), rows);
    }
}
