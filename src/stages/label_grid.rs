//! `label_grid`: the five labels on a regular grid of the CAN clock, from CAN alone (drives
//! without video, or labels to study before the video is in): one row per instant, the same
//! label columns as `align`, so `clip` cuts label-only clips from it.
//!
//! ```yaml
//! - id: grid
//!   type: label_grid
//!   input: decode.kinematics
//!   fps: 5                      # instants per second, on whole multiples of the period
//!   gap_periods: 5              # as in `align`
//!   max_gap_s: 0.5
//!   rel_speed_class_kmh: 2.0
//!   can_gap_s: 1.0             # as in `align`
//! ```

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch, TimestampNanosecondArray};
use arrow::datatypes::SchemaRef;
use serde::Deserialize;

use super::StageKind;
use super::align::{
    self, CoverageAcc, LabelSpec, coverage_schema, default_can_gap_s, default_class_kmh, default_gap_periods,
};
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::domain::labels;
use crate::domain::schema::TableKind;
pub use crate::domain::schema::grid_schema;
use crate::stage::{
    DriveCtx, InputMode, InputSlot, Instance, Operator, Out, Port, Report, Stage, StageCounts, WorkerCtx,
};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "label_grid",
    inputs: &[InputSlot { name: "input", tables: Some(&[TableKind::Kinematics]), mode: InputMode::Streamed }],
    parse,
    keys: super::keys_of::<GridSpec>,
    counters: &[&align::COVERAGE_MS, &align::COVERAGE_SEEN, &align::BLOCKS],
};

/// Rows per output batch.
const BATCH_ROWS: usize = 8192;

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct GridSpec {
    /// Instants per second, on whole multiples of the period.
    #[serde(default = "default_fps")]
    fps: f64,
    /// As in `align`.
    #[serde(default = "default_gap_periods")]
    gap_periods: f64,
    /// As in `align`.
    #[serde(default)]
    max_gap_s: Option<f64>,
    /// As in `align`.
    #[serde(default = "default_class_kmh")]
    rel_speed_class_kmh: f64,
    /// As in `align`.
    #[serde(default = "default_can_gap_s")]
    can_gap_s: f64,
}

fn default_fps() -> f64 {
    5.0
}

fn parse(node: &Node, ctx: &mut Ctx<'_>, _inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: GridSpec = stage_config(node, ctx.problems)?;
    let label_spec = LabelSpec {
        gap_periods: spec.gap_periods,
        max_gap_s: spec.max_gap_s,
        rel_speed_class_kmh: spec.rel_speed_class_kmh,
        can_gap_s: spec.can_gap_s,
    };
    let mut ok = label_spec.check(node, ctx);
    if !(spec.fps > 0.0 && spec.fps <= 1000.0) {
        ctx.problems.at(super::pos_of(node, "fps"), format!("`fps` must be in (0, 1000], not {}", spec.fps));
        ok = false;
    }
    if !ok {
        return None;
    }
    Some(Arc::new(LabelGrid {
        ports: [
            Port::new("frames", TableKind::Labels, grid_schema(spec.fps)),
            Port::new("coverage", TableKind::Coverage, coverage_schema()),
        ],
        period_ns: (1e9 / spec.fps).round() as i64,
        labels: label_spec,
    }))
}

/// The validated stage.
#[derive(Debug)]
pub struct LabelGrid {
    ports: [Port; 2],
    period_ns: i64,
    labels: LabelSpec,
}

impl Stage for LabelGrid {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn report(&self, c: &StageCounts<'_>) -> Report {
        let mut r = Report::default();
        align::coverage_report(c, &mut r);
        r
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(GridOp {
            schema: self.ports[0].schema.clone(),
            period_ns: self.period_ns,
            labels: self.labels.clone(),
            drives: HashMap::new(),
        }))
    }
}

struct GridOp {
    schema: SchemaRef,
    period_ns: i64,
    labels: LabelSpec,
    drives: HashMap<u64, Vec<RecordBatch>>,
}

impl Operator for GridOp {
    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, _out: &mut Out) {
        self.drives.entry(drive.seq).or_default().push(batch.clone());
    }

    fn on_drive_end(&mut self, drive: &DriveCtx, out: &mut Out) {
        let batches = self.drives.remove(&drive.seq).unwrap_or_default();
        let labels = self.labels.drive_labels(&batches);
        let first = labels.series.iter().filter_map(|s| s.t.first()).min().copied();
        let last = labels.series.iter().filter_map(|s| s.t.last()).max().copied();
        let mut cov = CoverageAcc::default();
        if let (Some(first), Some(last)) = (first, last) {
            let p = self.period_ns;
            let start = first.div_euclid(p) * p + if first.rem_euclid(p) == 0 { 0 } else { p };
            let times: Vec<i64> = (0..).map(|k| start + k * p).take_while(|&t| t <= last).collect();
            for chunk in times.chunks(BATCH_ROWS) {
                let rows: Vec<labels::FrameLabels> = chunk.iter().map(|&t| labels.at(t)).collect();
                for (t, r) in chunk.iter().zip(&rows) {
                    cov.push(Some(*t), r.can_covered, r.labelled);
                }
                let mut cols: Vec<ArrayRef> =
                    vec![Arc::new(TimestampNanosecondArray::from(chunk.to_vec()).with_timezone("UTC"))];
                cols.extend(labels::label_columns(&rows, self.labels.rel_speed_class_kmh));
                out.batch(0, RecordBatch::try_new(self.schema.clone(), cols).expect("grid schema"));
            }
        }
        cov.row(None, &labels, self.period_ns, false).emit(drive, 1, align::Labelled::GridInstants, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::harness::Harness;
    use arrow::array::{AsArray, BooleanArray, Float64Array};
    use arrow::datatypes::TimestampNanosecondType;

    #[test]
    fn the_grid_lies_on_whole_periods_inside_the_samples() {
        let t: Vec<i64> = (0..=50).map(|i| 1_050_000_000 + i * 20_000_000).collect();
        let n = t.len();
        let speed: Vec<f64> = (0..n).map(|i| i as f64).collect();
        let cols: Vec<ArrayRef> = vec![
            Arc::new(TimestampNanosecondArray::from(t.clone()).with_timezone("UTC")),
            Arc::new(arrow::array::UInt8Array::from(vec![0u8; n])),
            Arc::new(Float64Array::from(speed)),
            Arc::new(Float64Array::from(vec![0.5; n])),
            Arc::new(BooleanArray::from(vec![false; n])),
            Arc::new(Float64Array::from(vec![None; n])),
            Arc::new(Float64Array::from(vec![None; n])),
        ];
        let k = RecordBatch::try_new(crate::can::kinematics::kinematics_schema(), cols).unwrap();
        let stage = LabelGrid {
            ports: [
                Port::new("frames", TableKind::Labels, grid_schema(5.0)),
                Port::new("coverage", TableKind::Coverage, coverage_schema()),
            ],
            period_ns: 200_000_000,
            labels: LabelSpec { gap_periods: 5.0, max_gap_s: None, rel_speed_class_kmh: 2.0, can_gap_s: 1.0 },
        };
        let out = Harness::new(&stage).drive(&DriveCtx::new(0, "d", "."), &[(0, k)]);
        let b = &out.batches[0].1;
        let times: Vec<i64> = b.column(0).as_primitive::<TimestampNanosecondType>().values().iter().copied().collect();
        assert_eq!(times, vec![1_200_000_000, 1_400_000_000, 1_600_000_000, 1_800_000_000, 2_000_000_000]);
        // Speed is the sample index: (t - 1.05 s) / 20 ms.
        let speed = b.column_by_name("speed_kmh").unwrap().as_primitive::<arrow::datatypes::Float64Type>();
        assert_eq!(speed.value(0), 7.5);
        assert_eq!(b.column_by_name("labelled").unwrap().as_boolean().true_count(), 5);
        assert!(out.issues.is_empty());
    }
}
