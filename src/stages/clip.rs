//! `clip`: cuts a drive's labelled frames into fixed windows (the paper's 40 s of 200 frames at
//! 5 fps by default), only full windows inside usable blocks: a window is `seconds * fps`
//! consecutive frames, each covered by CAN (`can_covered`) and no more than 1.5 periods after
//! the one before, so a missing or failed video file or a CAN dropout ends a block. A label
//! missing for a moment inside a block (a message the logger dropped) is null in its frames and
//! counted in the clip's `label_coverage`. Windows start at a block's first frame and every
//! `stride_s` after it (default: no overlap).
//!
//! ```yaml
//! - id: clip
//!   type: clip
//!   input: split
//!   seconds: 40
//!   stride_s: 40                # < seconds overlaps windows, > seconds leaves frames out
//! ```
//!
//! Outputs: `frames` (the input's columns and `clip_id`, `clip_frame`, `augmentation`,
//! `origin_clip`; each clip is one batch) and `clips` (one row per clip). A clip's id is the
//! drive id and its first frame's CAN time in ms (`drive_1580765473200`): the same for any
//! number of workers and across reruns.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, BooleanArray, RecordBatch, StringArray, TimestampNanosecondArray, UInt32Array,
};
use arrow::datatypes::{DataType, SchemaRef, TimestampNanosecondType};
use serde::Deserialize;

use super::StageKind;
use super::align::{continues, frame_rate};
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::domain::schema::TableKind;
pub use crate::domain::schema::{clip_fields, clips_schema};
use crate::stage::{
    Counter, DriveCtx, DriveOutline, InputSlot, Instance, Issue, Operator, Out, Port, Reason, Report, Stage,
    StageCounts, WorkerCtx, Yield,
};

/// The registry entry.
pub const KIND: StageKind =
    StageKind { name: "clip", inputs: &[InputSlot::ANY], parse, keys: super::keys_of::<ClipSpec>, counters: &[&CLIPS] };

/// Clips cut.
pub static CLIPS: Counter = Counter { name: "clips", about: "clips cut" };

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct ClipSpec {
    /// Window length, seconds (the paper's 40 s).
    #[serde(default = "default_seconds")]
    seconds: f64,
    /// Seconds from one window's start to the next (default: `seconds`, no overlap).
    #[serde(default)]
    stride_s: Option<f64>,
    /// Frame rate of the input (default: what the frames' schema says).
    #[serde(default)]
    fps: Option<f64>,
}

fn default_seconds() -> f64 {
    40.0
}

fn parse(node: &Node, ctx: &mut Ctx<'_>, inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: ClipSpec = stage_config(node, ctx.problems)?;
    let input = inputs.first()?;
    let fps = frame_rate(node, ctx, input, spec.fps)?;
    let mut ok = true;
    for (col, want) in [("can_time", "a timestamp"), ("can_covered", "a boolean")] {
        let good = match input.schema.field_with_name(col).map(|f| f.data_type()) {
            Ok(DataType::Timestamp(arrow::datatypes::TimeUnit::Nanosecond, _)) => col == "can_time",
            Ok(DataType::Boolean) => col == "can_covered",
            _ => false,
        };
        if !good {
            ctx.problems.at(
                node.pos,
                format!(
                    "input `{}` has no `{col}` column ({want}): clip the output of `align` or `label_grid`",
                    input.name
                ),
            );
            ok = false;
        }
    }
    if let Some(f) = clip_fields().iter().find(|f| input.schema.field_with_name(f.name()).is_ok()) {
        ctx.problems.at(node.pos, format!("input `{}` is clipped already (it has `{}`)", input.name, f.name()));
        ok = false;
    }
    let frames = (spec.seconds * fps).round();
    let stride = (spec.stride_s.unwrap_or(spec.seconds) * fps).round();
    if !super::positive(frames) || !super::positive(stride) || frames < 1.0 || stride < 1.0 {
        ctx.problems.at(node.pos, format!("`seconds` and `stride_s` must each be at least one frame at {fps} fps"));
        ok = false;
    }
    if !ok {
        return None;
    }
    let schema = Arc::new(crate::domain::schema::clipped_schema(&input.schema));
    let with_split = input.schema.field_with_name("split").is_ok();
    Some(Arc::new(Clip {
        ports: [
            Port::new("frames", input.table.clipped(), schema),
            Port::new("clips", TableKind::Clips, clips_schema(with_split)),
        ],
        frames: frames as usize,
        stride: stride as usize,
        period_ns: (1e9 / fps).round() as i64,
    }))
}

/// The validated stage.
#[derive(Debug)]
pub struct Clip {
    ports: [Port; 2],
    frames: usize,
    stride: usize,
    period_ns: i64,
}

impl Stage for Clip {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn report(&self, c: &StageCounts<'_>) -> Report {
        let mut r = Report::default();
        let clips = c.get(&CLIPS);
        r.field(CLIPS.name, clips);
        if clips > 0 {
            r.line(format!("clips:       {clips}"));
        }
        r
    }

    fn forecast(&self, drive: &DriveOutline<'_>) -> Vec<Yield> {
        let seconds = |frames: usize| (frames as i64 * self.period_ns) as f64 / 1e9;
        let (len, stride) = (seconds(self.frames), seconds(self.stride));
        let full = |s: f64| if s >= len { ((s - len) / stride + 1e-9).floor() as u64 + 1 } else { 0 };
        vec![Yield::Clips(drive.both.iter().map(|(a, b)| full((b - a) as f64 / 1e9)).sum())]
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(ClipOp {
            frames: self.frames,
            stride: self.stride,
            period_ns: self.period_ns,
            schema: self.ports[0].schema.clone(),
            clips_schema: self.ports[1].schema.clone(),
            drives: HashMap::new(),
        }))
    }
}

/// A drive's current block: the frames since its start not yet past every window they are in.
#[derive(Default)]
struct Run {
    batches: Vec<RecordBatch>,
    rows: usize,
    /// Frames still to pass over before the next window starts (`stride_s > seconds`).
    skip: usize,
    last: Option<i64>,
}

struct ClipOp {
    frames: usize,
    stride: usize,
    period_ns: i64,
    schema: SchemaRef,
    clips_schema: SchemaRef,
    drives: HashMap<u64, Run>,
}

impl ClipOp {
    /// Adds rows `[a, b)` of `batch` (one stretch of a block) and emits every window now full.
    fn extend(&mut self, drive: &DriveCtx, batch: &RecordBatch, a: usize, b: usize, out: &mut Out) {
        let (n, stride) = (self.frames, self.stride);
        let run = self.drives.entry(drive.seq).or_default();
        let mut a = a;
        let passed = run.skip.min(b - a);
        run.skip -= passed;
        a += passed;
        if a < b {
            run.batches.push(batch.slice(a, b - a));
            run.rows += b - a;
        }
        let mut full = Vec::new();
        while run.rows >= n {
            full.push(front(&run.batches, n));
            let dropped = stride.min(run.rows);
            drop_front(&mut run.batches, dropped);
            run.rows -= dropped;
            run.skip = stride - dropped;
        }
        for clip in full {
            if let Err(e) = self.emit(drive, &clip, out) {
                out.issue(Issue::new(drive, Reason::StageFailed, format!("a clip could not be built: {e}")));
            }
        }
    }

    /// Emits a clip (its frames as `parts`, slices of the input) as bounded batches of at most
    /// [`PART_ROWS`] frames that share the input's pixels, and its clips row.
    fn emit(&self, drive: &DriveCtx, parts: &[RecordBatch], out: &mut Out) -> Result<(), arrow::error::ArrowError> {
        let n: usize = parts.iter().map(|p| p.num_rows()).sum();
        let (first, last) = (&parts[0], parts.last().expect("a clip has frames"));
        let can_of = |b: &RecordBatch, i: usize| {
            b.column_by_name("can_time").expect("checked").as_primitive::<TimestampNanosecondType>().value(i)
        };
        let start = can_of(first, 0);
        let id = format!("{}_{}", drive.id, start.div_euclid(1_000_000));
        let mut k = 0;
        for part in parts {
            let mut at = 0;
            while at < part.num_rows() {
                let rows = PART_ROWS.min(part.num_rows() - at);
                let mut cols: Vec<ArrayRef> = part.slice(at, rows).columns().to_vec();
                cols.push(Arc::new(StringArray::from(vec![id.as_str(); rows])));
                cols.push(Arc::new(UInt32Array::from_iter_values(k as u32..(k + rows) as u32)));
                cols.push(arrow::array::new_null_array(&DataType::Utf8, rows));
                cols.push(arrow::array::new_null_array(&DataType::Utf8, rows));
                out.batch(0, RecordBatch::try_new(self.schema.clone(), cols)?);
                (at, k) = (at + rows, k + rows);
            }
        }
        let cam = |b: &RecordBatch, i: usize| {
            let t = b.column_by_name("time")?.as_primitive_opt::<TimestampNanosecondType>()?.clone();
            t.is_valid(i).then(|| t.value(i) + self.period_ns)
        };
        let count = |name: &str| -> Option<usize> {
            parts.iter().map(|p| p.column_by_name(name).and_then(|c| c.as_boolean_opt().map(|b| b.true_count()))).sum()
        };
        let lead_frames = count("lead_present").unwrap_or(0) as u32;
        let labelled = count("labelled").unwrap_or(n) as u32;
        let split = first.column_by_name("split").map(|c| c.as_string::<i32>().value(0).to_string());
        out.batch(
            1,
            clip_row(
                &self.clips_schema,
                &id,
                split.as_deref(),
                (start, can_of(last, last.num_rows() - 1) + self.period_ns),
                (cam(first, 0).map(|t| t - self.period_ns), cam(last, last.num_rows() - 1)),
                (n as u32, labelled, lead_frames),
            )?,
        );
        out.count(&CLIPS, 1);
        Ok(())
    }
}

/// A clip leaves the stage as batches of at most this many frames (5 s at 5 fps; 4.9 MiB at
/// 256 x 256), not as one batch of all its frames (39 MiB for 40 s): the allocator reuses the
/// memory of bounded batches, where each batch that large is mapped afresh and faulted in.
pub const PART_ROWS: usize = 25;

/// One row of the clips table (not augmented); `counts` are the frames, those with every
/// label, and those with a lead car.
pub fn clip_row(
    schema: &SchemaRef,
    id: &str,
    split: Option<&str>,
    can: (i64, i64),
    camera: (Option<i64>, Option<i64>),
    (frame_count, labelled, lead_frames): (u32, u32, u32),
) -> Result<RecordBatch, arrow::error::ArrowError> {
    let ts = |v: Option<i64>| Arc::new(TimestampNanosecondArray::from(vec![v]).with_timezone("UTC")) as ArrayRef;
    let mut cols: Vec<ArrayRef> = vec![Arc::new(StringArray::from(vec![id]))];
    if schema.field_with_name("split").is_ok() {
        cols.push(Arc::new(StringArray::from(vec![split.unwrap_or_default()])));
    }
    cols.extend([
        ts(Some(can.0)),
        ts(Some(can.1)),
        ts(camera.0),
        ts(camera.1),
        Arc::new(UInt32Array::from(vec![frame_count])) as ArrayRef,
        Arc::new(UInt32Array::from(vec![labelled])),
        Arc::new(arrow::array::Float64Array::from(vec![labelled as f64 / frame_count.max(1) as f64])),
        Arc::new(UInt32Array::from(vec![lead_frames])),
        arrow::array::new_null_array(&DataType::Utf8, 1),
        arrow::array::new_null_array(&DataType::Utf8, 1),
    ]);
    RecordBatch::try_new(schema.clone(), cols)
}

/// The first `n` rows of `batches` (which hold at least that many), as slices.
fn front(batches: &[RecordBatch], n: usize) -> Vec<RecordBatch> {
    let mut out = Vec::new();
    let mut left = n;
    for b in batches {
        if left == 0 {
            break;
        }
        let k = b.num_rows().min(left);
        out.push(b.slice(0, k));
        left -= k;
    }
    out
}

/// Drops the first `n` rows of `batches`.
fn drop_front(batches: &mut Vec<RecordBatch>, n: usize) {
    let mut left = n;
    while left > 0 && !batches.is_empty() {
        let rows = batches[0].num_rows();
        if rows <= left {
            left -= rows;
            batches.remove(0);
        } else {
            batches[0] = batches[0].slice(left, rows - left);
            left = 0;
        }
    }
}

impl Operator for ClipOp {
    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, out: &mut Out) {
        let can = batch.column_by_name("can_time").expect("checked").as_primitive::<TimestampNanosecondType>().clone();
        let covered: BooleanArray = batch.column_by_name("can_covered").expect("checked").as_boolean().clone();
        let labelled = batch.column_by_name("labelled").and_then(|c| c.as_boolean_opt().cloned());
        // Stretches of this batch inside one block: [a, i).
        let mut a = 0;
        for i in 0..batch.num_rows() {
            let good = covered.is_valid(i) && covered.value(i) && can.is_valid(i);
            let t = can.is_valid(i).then(|| can.value(i));
            let run = self.drives.entry(drive.seq).or_default();
            let joins = good && run.last.zip(t).is_some_and(|(p, t)| continues(p, t, self.period_ns));
            // A block starts at a frame with every label: CAN can cover a frame before its
            // first lead message, and a clip that began there would begin with no labels.
            let starts = good && labelled.as_ref().is_none_or(|l| l.is_valid(i) && l.value(i));
            if !joins {
                // The block ends before row i: add what this batch gave it, then start anew.
                if a < i {
                    self.extend(drive, batch, a, i, out);
                }
                let run = self.drives.entry(drive.seq).or_default();
                *run = Run::default();
                a = if starts { i } else { i + 1 };
            }
            let in_block = joins || starts;
            self.drives.get_mut(&drive.seq).expect("run").last = if in_block { t } else { None };
        }
        if a < batch.num_rows() {
            self.extend(drive, batch, a, batch.num_rows(), out);
        }
    }

    fn on_drive_end(&mut self, drive: &DriveCtx, _out: &mut Out) {
        self.drives.remove(&drive.seq);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::time_type;
    use crate::stage::harness::Harness;
    use arrow::datatypes::{Field, Schema};

    const P: i64 = 200_000_000;

    fn input(times: &[i64], covered: &[bool]) -> RecordBatch {
        input_with(times, covered, None)
    }

    /// Frames at `times`, covered by CAN as `covered` says, with a `labelled` column if given.
    fn input_with(times: &[i64], covered: &[bool], labelled: Option<&[bool]>) -> RecordBatch {
        let mut fields = vec![
            Field::new("can_time", time_type(), true),
            Field::new("speed_kmh", DataType::Float64, true),
            Field::new("can_covered", DataType::Boolean, false),
        ];
        let mut cols: Vec<ArrayRef> = vec![
            Arc::new(TimestampNanosecondArray::from(times.to_vec()).with_timezone("UTC")),
            Arc::new(arrow::array::Float64Array::from(vec![1.0; times.len()])),
            Arc::new(BooleanArray::from(covered.to_vec())),
        ];
        if let Some(l) = labelled {
            fields.push(Field::new("labelled", DataType::Boolean, false));
            cols.push(Arc::new(BooleanArray::from(l.to_vec())));
        }
        let meta = HashMap::from([("dashflow.fps".to_string(), "5".to_string())]);
        RecordBatch::try_new(Arc::new(Schema::new_with_metadata(fields, meta)), cols).unwrap()
    }

    fn stage(frames: usize, stride: usize) -> Clip {
        stage_for(input(&[], &[]).schema(), frames, stride)
    }

    fn stage_for(schema: SchemaRef, frames: usize, stride: usize) -> Clip {
        let mut fields: Vec<Field> = schema.fields().iter().map(|f| f.as_ref().clone()).collect();
        fields.extend(clip_fields());
        Clip {
            ports: [
                Port::new("frames", TableKind::ClipFrames, Arc::new(Schema::new(fields))),
                Port::new("clips", TableKind::Clips, clips_schema(false)),
            ],
            frames,
            stride,
            period_ns: P,
        }
    }

    /// Each clip's id and frames, in order (a clip may come in several batches).
    fn clip_ids(out: &Out) -> Vec<(String, usize)> {
        let mut ids: Vec<(String, usize)> = Vec::new();
        for (_, b) in out.batches.iter().filter(|b| b.0 == 0) {
            let id = b.column_by_name("clip_id").unwrap().as_string::<i32>().value(0).to_string();
            match ids.last_mut() {
                Some((last, n)) if *last == id => *n += b.num_rows(),
                _ => ids.push((id, b.num_rows())),
            }
        }
        ids
    }

    #[test]
    fn only_full_windows_inside_blocks_across_batches() {
        // 0..23 labelled, 24 not, 25..34 labelled, then a time gap, 40..52.
        let times: Vec<i64> = (0..35).chain(40..53).map(|i| i * P).collect();
        let labelled: Vec<bool> = times.iter().map(|t| t / P != 24).collect();
        let b = input(&times, &labelled);
        let batches: Vec<(usize, RecordBatch)> =
            (0..b.num_rows()).step_by(7).map(|i| (0, b.slice(i, 7.min(b.num_rows() - i)))).collect();
        let out = Harness::new(&stage(10, 10)).drive(&DriveCtx::new(0, "d", "."), &batches);
        assert_eq!(
            clip_ids(&out),
            vec![("d_0".into(), 10), ("d_2000".into(), 10), ("d_5000".into(), 10), ("d_8000".into(), 10)]
        );
        assert_eq!(crate::stage::harness::stat(&out, &CLIPS), 4);
        let clips: Vec<&RecordBatch> = out.batches.iter().filter(|b| b.0 == 1).map(|b| &b.1).collect();
        let end = clips[0].column_by_name("end_can_time").unwrap().as_primitive::<TimestampNanosecondType>().value(0);
        assert_eq!(end, 10 * P);
    }

    // On 3 generated drives (seed 5) a clip began one frame before the first CAN label: its
    // first frame had no labels, and became a null `observation.lead_present` in the LeRobot
    // export, which crashes a PyTorch DataLoader over it.
    #[test]
    fn a_block_starts_at_a_frame_with_every_label() {
        // Covered from frame 0, labelled from frame 2.
        let times: Vec<i64> = (0..12).map(|i| i * P).collect();
        let labelled: Vec<bool> = (0..12).map(|i| i >= 2).collect();
        let b = input_with(&times, &[true; 12], Some(&labelled));
        let mut h = Harness::new(&stage_for(b.schema(), 5, 5));
        let d = DriveCtx::new(0, "d", "/x");
        h.start(&d);
        let out = h.batch(&d, 0, &b);
        assert_eq!(clip_ids(&out), vec![("d_400".to_string(), 5), ("d_1400".to_string(), 5)]);
        let first = &out.batches.iter().find(|b| b.0 == 0).unwrap().1;
        assert!(first.column_by_name("labelled").unwrap().as_boolean().value(0));
    }

    #[test]
    fn strides_overlap_or_skip() {
        let times: Vec<i64> = (0..20).map(|i| i * P).collect();
        let b = input(&times, &[true; 20]);
        let ids = |frames, stride| {
            let out = Harness::new(&stage(frames, stride)).drive(&DriveCtx::new(0, "d", "."), &[(0, b.clone())]);
            clip_ids(&out).into_iter().map(|c| c.0).collect::<Vec<_>>()
        };
        assert_eq!(ids(10, 5), vec!["d_0", "d_1000", "d_2000"]);
        assert_eq!(ids(5, 7), vec!["d_0", "d_1400", "d_2800"]);
        assert_eq!(ids(5, 8), vec!["d_0", "d_1600"]);
    }

    /// A long clip leaves the stage in batches of at most [`PART_ROWS`] frames, numbered on
    /// across them, with one clips row.
    #[test]
    fn a_long_clip_goes_out_in_bounded_batches() {
        let times: Vec<i64> = (0..60).map(|i| i * P).collect();
        let b = input(&times, &[true; 60]);
        let out = Harness::new(&stage(60, 60)).drive(&DriveCtx::new(0, "d", "."), &[(0, b)]);
        let frames: Vec<&RecordBatch> = out.batches.iter().filter(|b| b.0 == 0).map(|b| &b.1).collect();
        assert_eq!(frames.iter().map(|b| b.num_rows()).collect::<Vec<_>>(), vec![25, 25, 10]);
        let numbers: Vec<u32> = frames
            .iter()
            .flat_map(|b| {
                b.column_by_name("clip_frame").unwrap().as_primitive::<arrow::datatypes::UInt32Type>().values().to_vec()
            })
            .collect();
        assert_eq!(numbers, (0..60).collect::<Vec<_>>());
        let clips: Vec<&RecordBatch> = out.batches.iter().filter(|b| b.0 == 1).map(|b| &b.1).collect();
        assert_eq!(clips.len(), 1);
        assert_eq!(
            clips[0].column_by_name("frame_count").unwrap().as_primitive::<arrow::datatypes::UInt32Type>().value(0),
            60
        );
    }
}
