//! The five labels of a frame, taken from a drive's sparse kinematics table at any instant of
//! the CAN clock. Plain functions over arrays; the `align` and `label_grid` stages use them.
//!
//! Each label has its own samples (the kinematics rows that carry it) and is taken on its own:
//! numeric labels linearly between the samples around the instant, `lead_present` held from the
//! last sample at or before it. Lead distance and relative speed exist only while a lead car is
//! present. No value is made across a gap: where the samples around the instant are further
//! apart than the label's threshold (by default [`DEFAULT_GAP_PERIODS`] of its mean sample
//! period in the drive), or the instant lies outside the samples, the label is null.
//!
//! Apart from the labels, an instant is *covered by CAN* when the kinematics rows around it (of
//! any label) are no more than the CAN gap apart (default [`DEFAULT_CAN_GAP_NS`]): a longer
//! silence is the logger's dropout, and it ends a usable block. Real loggers drop single
//! messages all the time (the RAV4 log's SPEED frames arrive 40 ms apart in bursts, with
//! pauses of up to 1.4 s), which nulls one label for a moment but does not end the block.

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::TimestampNanosecondType;

/// The labels, in the order of the output columns.
pub const LABELS: [&str; 5] = ["speed_kmh", "yaw_rate_dps", "lead_present", "lead_distance_m", "lead_rel_speed_kmh"];

/// Histogram bins of a numeric label, as the dataset description and the statistics table use
/// them: (first edge, bin width, bins).
pub fn histogram_bins(label: &str) -> (f64, f64, usize) {
    match label {
        "speed_kmh" => (0.0, 5.0, 32),
        "yaw_rate_dps" => (-40.0, 2.5, 32),
        "lead_distance_m" => (0.0, 5.0, 32),
        _ => (-40.0, 2.5, 32),
    }
}

/// The unit of each label of [`LABELS`].
pub const UNITS: [&str; 5] = ["km/h", "deg/s", "bool", "m", "km/h"];

/// A label is null where its samples are further apart than this many of its mean periods.
pub const DEFAULT_GAP_PERIODS: f64 = 5.0;

/// No kinematics row for longer than this ends a usable block, ns.
pub const DEFAULT_CAN_GAP_NS: i64 = 1_000_000_000;

/// The samples of one label: times (ns, CAN clock, sorted) and values. For the lead distance
/// and relative speed, a sample without a lead car has the value NaN; for `lead_present`, the
/// value is 1.0 or 0.0.
#[derive(Debug, Clone, Default)]
pub struct Series {
    /// Sample times, ns, sorted.
    pub t: Vec<i64>,
    /// Values.
    pub v: Vec<f64>,
    /// Samples further apart than this (ns) leave a gap.
    pub max_gap_ns: i64,
}

/// A label at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Taken {
    /// The value, or `None` (a gap, outside the samples, or no lead car).
    pub value: Option<f64>,
    /// Time to the nearest sample, ns (`None` without samples).
    pub nearest_ns: Option<i64>,
}

impl Series {
    /// Sets the gap threshold: `max_gap_ns` if given, else `periods` times the mean spacing of
    /// the samples' distinct times (the mean, not the median: loggers deliver a message in
    /// bursts, so the median spacing is the burst's, far below the message's real rate).
    pub fn with_gap(mut self, max_gap_ns: Option<i64>, periods: f64) -> Self {
        self.max_gap_ns = max_gap_ns.unwrap_or_else(|| {
            let distinct = 1 + self.t.windows(2).filter(|w| w[1] > w[0]).count();
            match (self.t.first(), self.t.last()) {
                (Some(a), Some(b)) if distinct >= 2 => ((b - a) as f64 / (distinct - 1) as f64 * periods) as i64,
                _ => 0,
            }
        });
        self
    }

    /// The samples at or before `t` (index of the last) and after it (index of the first).
    fn around(&self, t: i64) -> (Option<usize>, Option<usize>) {
        let i = self.t.partition_point(|&s| s <= t);
        (i.checked_sub(1), (i < self.t.len()).then_some(i))
    }

    fn nearest(&self, t: i64, prev: Option<usize>, next: Option<usize>) -> Option<i64> {
        let a = prev.map(|p| t - self.t[p]);
        let b = next.map(|n| self.t[n] - t);
        match (a, b) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// Whether `t` lies between two samples that are close enough (or on a sample).
    fn bracket(&self, t: i64) -> Option<(usize, Option<usize>)> {
        match self.around(t) {
            (Some(p), _) if self.t[p] == t => Some((p, None)),
            (Some(p), Some(n)) if self.t[n] - self.t[p] <= self.max_gap_ns => Some((p, Some(n))),
            _ => None,
        }
    }

    /// Linear between the samples around `t`. A NaN sample (no lead car) on one side gives the
    /// other side's value, held; on both sides, `None`.
    pub fn linear(&self, t: i64) -> Taken {
        let (prev, next) = self.around(t);
        let nearest_ns = self.nearest(t, prev, next);
        let value = self.bracket(t).and_then(|(p, n)| {
            let a = self.v[p];
            let Some(n) = n else { return (!a.is_nan()).then_some(a) };
            let b = self.v[n];
            match (a.is_nan(), b.is_nan()) {
                (false, false) => {
                    let u = (t - self.t[p]) as f64 / (self.t[n] - self.t[p]) as f64;
                    Some(a + (b - a) * u)
                }
                (false, true) => Some(a),
                (true, false) => Some(b),
                (true, true) => None,
            }
        });
        Taken { value, nearest_ns }
    }

    /// The last sample at or before `t`, held (booleans: never a fraction).
    pub fn hold(&self, t: i64) -> Taken {
        let (prev, next) = self.around(t);
        let nearest_ns = self.nearest(t, prev, next);
        let value = self.bracket(t).map(|(p, _)| self.v[p]);
        Taken { value, nearest_ns }
    }
}

/// The five labels' samples of one drive.
#[derive(Debug, Clone, Default)]
pub struct DriveLabels {
    /// One series per label of [`LABELS`].
    pub series: [Series; 5],
    /// The times of every kinematics row (any label), with the CAN gap as threshold.
    pub rows: Series,
}

/// The labels of a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameLabels {
    /// Values in the order of [`LABELS`] (lead present as 0 / 1).
    pub values: [Option<f64>; 5],
    /// Time to the nearest sample of each label, ns.
    pub nearest_ns: [Option<i64>; 5],
    /// Every label known (lead distance and relative speed null only because no lead car).
    pub labelled: bool,
    /// The instant is covered by CAN (no dropout longer than the CAN gap around it).
    pub can_covered: bool,
}

impl FrameLabels {
    /// No labels (no CAN time).
    pub const NONE: FrameLabels =
        FrameLabels { values: [None; 5], nearest_ns: [None; 5], labelled: false, can_covered: false };
}

impl DriveLabels {
    /// Collects the samples of each label from a drive's kinematics batches (any order; rows
    /// with a null time are skipped). `max_gap_ns` overrides the per-label threshold of
    /// `periods` mean periods; `can_gap_ns` is the dropout that ends a block.
    pub fn from_kinematics(batches: &[RecordBatch], max_gap_ns: Option<i64>, periods: f64, can_gap_ns: i64) -> Self {
        let mut rows: Vec<(i64, [Option<f64>; 5])> = Vec::new();
        for b in batches {
            let col = |name: &str| b.column_by_name(name);
            let Some(time) = col("time") else { continue };
            let time = time.as_primitive::<TimestampNanosecondType>();
            let f = |name: &str| col(name).map(|c| c.as_primitive::<arrow::datatypes::Float64Type>().clone());
            let (speed, yaw, dist, rel) =
                (f("speed_kmh"), f("yaw_rate_dps"), f("lead_distance_m"), f("lead_rel_speed_kmh"));
            let lead = col("lead_present").map(|c| c.as_boolean().clone());
            let get = |a: &Option<arrow::array::Float64Array>, i: usize| {
                a.as_ref().filter(|a| a.is_valid(i)).map(|a| a.value(i))
            };
            for i in 0..b.num_rows() {
                if time.is_null(i) {
                    continue;
                }
                let lp = lead.as_ref().filter(|a| a.is_valid(i)).map(|a| a.value(i));
                // A sample without a lead car is a sample of distance and relative speed too:
                // it says there is none.
                let no_lead = lp == Some(false);
                let lead_val = |v: Option<f64>| if no_lead { Some(f64::NAN) } else { v };
                let vals = [
                    get(&speed, i),
                    get(&yaw, i),
                    lp.map(|p| if p { 1.0 } else { 0.0 }),
                    lead_val(get(&dist, i)),
                    lead_val(get(&rel, i)),
                ];
                rows.push((time.value(i), vals));
            }
        }
        rows.sort_by_key(|r| r.0);
        let series = std::array::from_fn(|k| {
            let mut s = Series::default();
            for (t, v) in &rows {
                if let Some(v) = v[k] {
                    s.t.push(*t);
                    s.v.push(v);
                }
            }
            s.with_gap(max_gap_ns, periods)
        });
        let mut t: Vec<i64> = rows.iter().map(|r| r.0).collect();
        t.dedup();
        let rows = Series { v: vec![0.0; t.len()], t, max_gap_ns: can_gap_ns };
        Self { series, rows }
    }

    /// The labels at CAN time `t` (ns).
    pub fn at(&self, t: i64) -> FrameLabels {
        let [speed, yaw, lead, dist, rel] = &self.series;
        let lp = lead.hold(t);
        let present = lp.value.map(|v| v > 0.5);
        let lead_only = |s: &Series| {
            let taken = s.linear(t);
            Taken { value: if present == Some(true) { taken.value } else { None }, ..taken }
        };
        let taken = [speed.linear(t), yaw.linear(t), lp, lead_only(dist), lead_only(rel)];
        let values = taken.map(|x| x.value);
        let labelled = values[0].is_some()
            && values[1].is_some()
            && match present {
                Some(true) => values[3].is_some() && values[4].is_some(),
                Some(false) => true,
                None => false,
            };
        let can_covered = self.rows.bracket(t).is_some();
        FrameLabels { values, nearest_ns: taken.map(|x| x.nearest_ns), labelled, can_covered }
    }

    /// The spans of the CAN clock (ns, sorted, disjoint) covered by CAN: between kinematics
    /// rows no further apart than the CAN gap.
    pub fn covered(&self) -> Vec<(i64, i64)> {
        self.rows.spans()
    }
}

impl Series {
    /// Stretches between consecutive samples no further apart than the threshold, merged.
    pub fn spans(&self) -> Vec<(i64, i64)> {
        let mut out: Vec<(i64, i64)> = Vec::new();
        for w in self.t.windows(2) {
            if w[1] - w[0] <= self.max_gap_ns {
                match out.last_mut() {
                    Some(last) if last.1 >= w[0] => last.1 = last.1.max(w[1]),
                    _ => out.push((w[0], w[1])),
                }
            }
        }
        out
    }
}

/// Merges spans (any order) into sorted disjoint ones, joining those closer than `join_ns`.
pub fn merge(mut spans: Vec<(i64, i64)>, join_ns: i64) -> Vec<(i64, i64)> {
    spans.sort_unstable();
    let mut out: Vec<(i64, i64)> = Vec::new();
    for (a, b) in spans {
        match out.last_mut() {
            Some(last) if a - last.1 <= join_ns => last.1 = last.1.max(b),
            _ => out.push((a, b)),
        }
    }
    out
}

/// Total length of spans, ns.
pub fn total(spans: &[(i64, i64)]) -> i64 {
    spans.iter().map(|(a, b)| b - a).sum()
}

/// The relative-speed class of a lead car: `closing` below `-threshold` km/h, `opening`
/// above `threshold`, `steady` between.
pub fn rel_speed_class(rel_kmh: Option<f64>, threshold: f64) -> Option<&'static str> {
    rel_kmh.map(|r| {
        if r < -threshold {
            "closing"
        } else if r > threshold {
            "opening"
        } else {
            "steady"
        }
    })
}

/// A label column's values as `f64`, whatever its numeric type: the dataset builder writes
/// labels as `Float64`, `infer` its outputs as `Float32`, and a table may hold either under a
/// label's name. `lead_present` is read as 0 / 1, and only when it is boolean. `None` for a
/// column of another type, which is then not that label (and is not described as one).
pub fn label_values(label: &str, col: &arrow::array::ArrayRef) -> Option<arrow::array::Float64Array> {
    use arrow::datatypes::DataType;
    let t = col.data_type();
    let ok = if label == "lead_present" { *t == DataType::Boolean } else { t.is_numeric() };
    if !ok {
        return None;
    }
    let f = arrow::compute::cast(col, &DataType::Float64).ok()?;
    Some(f.as_primitive::<arrow::datatypes::Float64Type>().clone())
}

/// The label columns added to a table of instants: the five labels, the lead relative-speed
/// class, the time to each label's nearest sample, and whether the row has every label.
pub fn label_fields() -> Vec<arrow::datatypes::Field> {
    use arrow::datatypes::{DataType, Field};
    let mut f = vec![
        Field::new("speed_kmh", DataType::Float64, true),
        Field::new("yaw_rate_dps", DataType::Float64, true),
        Field::new("lead_present", DataType::Boolean, true),
        Field::new("lead_distance_m", DataType::Float64, true),
        Field::new("lead_rel_speed_kmh", DataType::Float64, true),
        Field::new("lead_rel_speed_class", DataType::Utf8, true),
    ];
    for l in LABELS {
        f.push(Field::new(format!("{l}_nearest_ns"), DataType::Int64, true));
    }
    f.push(Field::new("labelled", DataType::Boolean, false));
    f.push(Field::new("can_covered", DataType::Boolean, false));
    f
}

/// The columns of [`label_fields`] for `rows`.
pub fn label_columns(rows: &[FrameLabels], class_threshold_kmh: f64) -> Vec<arrow::array::ArrayRef> {
    use arrow::array::{ArrayRef, BooleanArray, Float64Array, Int64Array, StringArray};
    use std::sync::Arc;
    let num = |k: usize| Arc::new(rows.iter().map(|r| r.values[k]).collect::<Float64Array>()) as ArrayRef;
    let mut cols = vec![
        num(0),
        num(1),
        Arc::new(rows.iter().map(|r| r.values[2].map(|v| v > 0.5)).collect::<BooleanArray>()) as ArrayRef,
        num(3),
        num(4),
        Arc::new(rows.iter().map(|r| rel_speed_class(r.values[4], class_threshold_kmh)).collect::<StringArray>()),
    ];
    for k in 0..5 {
        cols.push(Arc::new(rows.iter().map(|r| r.nearest_ns[k]).collect::<Int64Array>()));
    }
    cols.push(Arc::new(BooleanArray::from(rows.iter().map(|r| r.labelled).collect::<Vec<_>>())));
    cols.push(Arc::new(BooleanArray::from(rows.iter().map(|r| r.can_covered).collect::<Vec<_>>())));
    cols
}

#[cfg(test)]
mod tests {
    use super::*;

    fn series(t: &[i64], v: &[f64], gap: i64) -> Series {
        Series { t: t.to_vec(), v: v.to_vec(), max_gap_ns: gap }
    }

    #[test]
    fn numeric_labels_are_linear_and_never_cross_a_gap() {
        let s = series(&[0, 100, 200, 1000], &[0.0, 10.0, 20.0, 100.0], 150);
        assert_eq!(s.linear(50).value, Some(5.0));
        assert_eq!(s.linear(100).value, Some(10.0));
        assert_eq!(s.linear(150).nearest_ns, Some(50));
        // 200 .. 1000 is a gap.
        assert_eq!(s.linear(500), Taken { value: None, nearest_ns: Some(300) });
        // Outside the samples.
        assert_eq!(s.linear(-1).value, None);
        assert_eq!(s.linear(1001).value, None);
        assert_eq!(s.linear(1000).value, Some(100.0));
    }

    #[test]
    fn booleans_are_held_not_interpolated() {
        let s = series(&[0, 100], &[1.0, 0.0], 150);
        assert_eq!(s.hold(99).value, Some(1.0));
        assert_eq!(s.hold(100).value, Some(0.0));
    }

    #[test]
    fn the_gap_threshold_is_a_multiple_of_the_mean_period() {
        // Mean spacing 100: threshold 500.
        let s = series(&[0, 10, 20, 30, 400], &[0.0; 5], 0).with_gap(None, 5.0);
        assert_eq!(s.max_gap_ns, 500);
        assert_eq!(s.spans(), vec![(0, 400)]);
        let s = series(&[0, 10, 20, 30, 400], &[0.0; 5], 0).with_gap(None, 3.0);
        assert_eq!(s.spans(), vec![(0, 30)]);
        assert_eq!(series(&[0, 10], &[0.0; 2], 0).with_gap(Some(7), 5.0).max_gap_ns, 7);
    }

    #[test]
    fn lead_fields_exist_only_with_a_lead_car() {
        let mut d = DriveLabels::default();
        let t = [0, 100, 200];
        d.series[0] = series(&t, &[50.0; 3], 150);
        d.series[1] = series(&t, &[1.0; 3], 150);
        d.series[2] = series(&t, &[1.0, 1.0, 0.0], 150);
        d.series[3] = series(&t, &[30.0, 20.0, f64::NAN], 150);
        d.series[4] = series(&t, &[-5.0, -5.0, f64::NAN], 150);
        let a = d.at(50);
        assert_eq!(a.values, [Some(50.0), Some(1.0), Some(1.0), Some(25.0), Some(-5.0)]);
        assert!(a.labelled);
        // The lead car is gone at 200: between, its last distance is held, never a fraction
        // towards a sentinel.
        assert_eq!(d.at(150).values[3], Some(20.0));
        let gone = d.at(200);
        assert_eq!(gone.values[2..], [Some(0.0), None, None]);
        assert!(gone.labelled);
        assert!(!d.at(300).labelled);
    }

    #[test]
    fn spans_merge() {
        assert_eq!(merge(vec![(20, 30), (0, 10), (11, 15)], 1), vec![(0, 15), (20, 30)]);
        assert_eq!(total(&[(0, 10), (20, 25)]), 15);
        assert_eq!(rel_speed_class(Some(-3.0), 2.0), Some("closing"));
        assert_eq!(rel_speed_class(Some(1.0), 2.0), Some("steady"));
        assert_eq!(rel_speed_class(None, 2.0), None);
    }
}
