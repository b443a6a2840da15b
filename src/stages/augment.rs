//! `augment`: the paper's two augmentations, each clip passed on with its augmented copies:
//! - `flip`: pixels mirrored left to right, yaw rate negated (a right turn becomes a left one),
//!   every other label kept;
//! - `reverse`: the clip's frames in reverse order, only `lead_present` and `lead_distance_m`
//!   kept (speed, yaw rate and relative speed do not survive time running backwards), the
//!   others null.
//!
//! ```yaml
//! - id: augment
//!   type: augment
//!   inputs: { frames: clip.frames, clips: clip.clips }
//!   flip: true
//!   reverse: true
//!   splits: [train]             # only these splits (default: every clip)
//! ```
//!
//! An augmented clip's id is its origin's with `_flip` or `_reverse`; `augmentation` and
//! `origin_clip` say what it is, in the frames and in the clips table.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, FixedSizeBinaryArray, RecordBatch, StringArray, UInt32Array};
use arrow::buffer::Buffer;
use arrow::datatypes::{Float64Type, SchemaRef};
use serde::Deserialize;

use super::StageKind;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::domain::schema::TableKind;
use crate::stage::{
    Counter, DriveCtx, InputMode, InputSlot, Instance, Issue, Operator, Out, Port, Reason, Report, Stage, StageCounts,
    WorkerCtx,
};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "augment",
    inputs: &[
        InputSlot { name: "frames", tables: None, mode: InputMode::Streamed },
        InputSlot { name: "clips", tables: Some(&[TableKind::Clips]), mode: InputMode::Streamed },
    ],
    parse,
    keys: super::keys_of::<AugmentSpec>,
    counters: &[&AUGMENTED_CLIPS],
};

/// Augmented clips made, per kind (part `[flip]`, `[reverse]`).
pub static AUGMENTED_CLIPS: Counter = Counter { name: "augmented_clips", about: "augmented copies of clips, per kind" };

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct AugmentSpec {
    /// Add each clip mirrored left to right, yaw rate negated.
    #[serde(default = "super::yes")]
    flip: bool,
    /// Add each clip in reverse frame order, only `lead_present` and `lead_distance_m` kept.
    #[serde(default = "super::yes")]
    reverse: bool,
    /// Augment only the clips of these splits (default: every clip).
    #[serde(default)]
    splits: Option<Vec<String>>,
}

/// Label columns nulled by a reversal (it keeps `lead_present` and `lead_distance_m`).
const REVERSE_NULLS: [&str; 4] = ["speed_kmh", "yaw_rate_dps", "lead_rel_speed_kmh", "lead_rel_speed_class"];

fn parse(node: &Node, ctx: &mut Ctx<'_>, inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: AugmentSpec = stage_config(node, ctx.problems)?;
    let (frames, clips) = (inputs.first()?, inputs.get(1)?);
    let mut ok = true;
    for col in ["clip_id", "clip_frame", "augmentation", "origin_clip", "yaw_rate_dps"] {
        if frames.schema.field_with_name(col).is_err() {
            ctx.problems.at(
                node.pos,
                format!("input `{}` has no `{col}`: augment the `frames` of a `clip` stage", frames.name),
            );
            ok = false;
        }
    }
    if spec.flip && frames.schema.field_with_name("image").is_ok() {
        ctx.problems.at(
            super::pos_of(node, "flip"),
            format!("input `{}` holds encoded images: `flip` needs decoded pixels (`encoding: tensor`)", frames.name),
        );
        ok = false;
    }
    let width = match frames.schema.field_with_name("pixels") {
        Ok(f) => match pixel_shape(f) {
            Some((_, w)) => Some(w),
            None => {
                ctx.problems.at(node.pos, "the `pixels` column does not say its shape (`dashflow.shape` [H,W,3])");
                ok = false;
                None
            }
        },
        Err(_) => None,
    };
    if spec.splits.is_some() && frames.schema.field_with_name("split").is_err() {
        ctx.problems.at(
            super::pos_of(node, "splits"),
            format!("input `{}` has no `split` column (add a `split` stage before `clip`)", frames.name),
        );
        ok = false;
    }
    if !ok {
        return None;
    }
    Some(Arc::new(Augment {
        ports: [
            Port::new("frames", frames.table, frames.schema.clone()),
            Port::new("clips", clips.table, clips.schema.clone()),
        ],
        flip: spec.flip,
        reverse: spec.reverse,
        splits: spec.splits,
        width,
    }))
}

/// (height, width) from a pixels field's `dashflow.shape`.
fn pixel_shape(f: &arrow::datatypes::Field) -> Option<(usize, usize)> {
    let v: Vec<usize> = serde_json::from_str(f.metadata().get("dashflow.shape")?).ok()?;
    match v[..] {
        [h, w, 3] => Some((h, w)),
        _ => None,
    }
}

/// The validated stage.
#[derive(Debug, Clone)]
pub struct Augment {
    ports: [Port; 2],
    flip: bool,
    reverse: bool,
    splits: Option<Vec<String>>,
    width: Option<usize>,
}

impl Stage for Augment {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn report(&self, c: &StageCounts<'_>) -> Report {
        let mut r = Report::default();
        let per: serde_json::Map<String, serde_json::Value> =
            c.by(&AUGMENTED_CLIPS).map(|(k, n)| (k.to_string(), n.into())).collect();
        if !per.is_empty() {
            let list: Vec<String> = per.iter().map(|(k, n)| format!("{n} {k}")).collect();
            r.line(format!("augmented:   {} clips", list.join(", ")));
        }
        r.field("augmented_clips", per);
        r
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(AugmentOp { stage: self.clone(), held: HashMap::new() }))
    }
}

/// Mirrors each `width`-pixel RGB row of every frame.
pub fn mirror(pixels: &FixedSizeBinaryArray, width: usize) -> FixedSizeBinaryArray {
    let size = pixels.value_length() as usize;
    let row = width * 3;
    let mut out = vec![0u8; pixels.len() * size];
    for (i, dst) in out.chunks_exact_mut(size).enumerate() {
        for (d, s) in dst.chunks_exact_mut(row).zip(pixels.value(i).chunks_exact(row)) {
            for (dp, sp) in d.chunks_exact_mut(3).zip(s.chunks_exact(3).rev()) {
                dp.copy_from_slice(sp);
            }
        }
    }
    FixedSizeBinaryArray::try_new(size as i32, Buffer::from_vec(out), pixels.nulls().cloned()).expect("same shape")
}

impl Augment {
    fn wanted(&self, batch: &RecordBatch) -> bool {
        let Some(splits) = &self.splits else { return true };
        batch.num_rows() > 0
            && batch
                .column_by_name("split")
                .and_then(|c| c.as_string_opt::<i32>())
                .is_some_and(|s| splits.iter().any(|x| x == s.value(0)))
    }

    /// An augmented copy of a batch: `kind` in `augmentation`, ids suffixed, columns replaced.
    fn copy(
        batch: &RecordBatch,
        kind: &str,
        replace: impl Fn(&str, &ArrayRef) -> Option<ArrayRef>,
    ) -> Result<RecordBatch, arrow::error::ArrowError> {
        let schema: SchemaRef = batch.schema();
        let n = batch.num_rows();
        let ids = batch.column_by_name("clip_id").expect("checked").as_string::<i32>().clone();
        let cols = schema
            .fields()
            .iter()
            .zip(batch.columns())
            .map(|(f, c)| match f.name().as_str() {
                "clip_id" => {
                    Arc::new(ids.iter().map(|v| v.map(|v| format!("{v}_{kind}"))).collect::<StringArray>()) as ArrayRef
                }
                "origin_clip" => Arc::new(ids.clone()),
                "augmentation" => Arc::new(StringArray::from(vec![kind; n])),
                name => replace(name, c).unwrap_or_else(|| c.clone()),
            })
            .collect();
        RecordBatch::try_new(schema, cols)
    }

    fn flipped(&self, batch: &RecordBatch) -> Result<RecordBatch, arrow::error::ArrowError> {
        let frames = batch.schema().field_with_name("clip_frame").is_ok();
        Self::copy(batch, "flip", |name, c| match name {
            "yaw_rate_dps" => {
                Some(Arc::new(arrow::compute::kernels::numeric::neg(c.as_primitive::<Float64Type>()).ok()?))
            }
            "pixels" if frames => Some(Arc::new(mirror(c.as_fixed_size_binary(), self.width?))),
            _ => None,
        })
    }

    /// The reversal of `batch`: a clips row as it is (relabelled), or a part of a clip of
    /// `clip_frames` frames with its rows in reverse order, each frame numbered from the end.
    fn reversed(
        batch: &RecordBatch,
        frames: bool,
        clip_frames: usize,
    ) -> Result<RecordBatch, arrow::error::ArrowError> {
        let n = batch.num_rows();
        let order = UInt32Array::from_iter_values((0..n as u32).rev());
        let b = if frames { arrow::compute::take_record_batch(batch, &order)? } else { batch.clone() };
        Self::copy(&b, "reverse", |name, c| {
            if name == "clip_frame" {
                let f = c.as_primitive::<arrow::datatypes::UInt32Type>();
                let last = clip_frames.saturating_sub(1) as u32;
                return Some(Arc::new(f.unary::<_, arrow::datatypes::UInt32Type>(|i| last.saturating_sub(i))));
            }
            let label = name.strip_suffix("_nearest_ns").unwrap_or(name);
            (frames && REVERSE_NULLS.contains(&label)).then(|| arrow::array::new_null_array(c.data_type(), n))
        })
    }
}

/// A worker's augment: the frames of each drive's current clip, held (shared, not copied) until
/// the clip ends, so that its reversal can start at its last frame. A clip comes in as several
/// bounded batches ([`super::clip::PART_ROWS`]); its copies go out as bounded batches too,
/// after the clip's last frame: the flipped parts, then the reversed ones (each clip's rows
/// together, as the LeRobot export reads them).
struct AugmentOp {
    stage: Augment,
    /// Per drive: the parts of the clip whose frames came last.
    held: HashMap<u64, Vec<RecordBatch>>,
}

impl AugmentOp {
    /// The held clip of `drive` is complete: its flipped and reversed parts go out.
    fn release(&mut self, drive: &DriveCtx, out: &mut Out) {
        let Some(parts) = self.held.remove(&drive.seq) else { return };
        let clip_frames = parts.iter().map(|p| p.num_rows()).sum();
        let mut emit = |r: Result<RecordBatch, arrow::error::ArrowError>, kind: &str| match r {
            Ok(b) => out.batch(0, b),
            Err(e) => out.issue(Issue::new(drive, Reason::StageFailed, format!("{kind} failed: {e}"))),
        };
        if self.stage.flip {
            for p in &parts {
                emit(self.stage.flipped(p), "flip");
            }
        }
        if self.stage.reverse {
            for p in parts.iter().rev() {
                emit(Augment::reversed(p, true, clip_frames), "reverse");
            }
        }
    }

    /// Frames of one clip (rows with one `clip_id`), passed on; a new clip releases the copies
    /// of the one before first.
    fn frames(&mut self, drive: &DriveCtx, batch: RecordBatch, out: &mut Out) {
        let id =
            |b: &RecordBatch| b.column_by_name("clip_id").expect("checked").as_string::<i32>().value(0).to_string();
        let held = self.held.get(&drive.seq).and_then(|h| h.first()).map(id);
        if held.is_some_and(|h| h != id(&batch)) {
            self.release(drive, out);
        }
        out.batch(0, batch.clone());
        if self.stage.wanted(&batch) {
            self.held.entry(drive.seq).or_default().push(batch);
        }
    }
}

impl Operator for AugmentOp {
    fn on_batch(&mut self, drive: &DriveCtx, input: usize, batch: &RecordBatch, out: &mut Out) {
        if input == 0 && batch.num_rows() > 0 {
            // Each run of rows with one clip id (a batch of the clip stage holds one clip's).
            let ids = batch.column_by_name("clip_id").expect("checked").as_string::<i32>().clone();
            let mut a = 0;
            for i in 1..=batch.num_rows() {
                if i == batch.num_rows() || ids.value(i) != ids.value(a) {
                    let run = if a == 0 && i == batch.num_rows() { batch.clone() } else { batch.slice(a, i - a) };
                    self.frames(drive, run, out);
                    a = i;
                }
            }
            return;
        }
        out.batch(input, batch.clone());
        if batch.num_rows() == 0 || !self.stage.wanted(batch) {
            return;
        }
        let mut emit = |r: Result<RecordBatch, arrow::error::ArrowError>, kind: &str| match r {
            Ok(b) => {
                out.count_in(&AUGMENTED_CLIPS, &[kind], b.num_rows() as i64);
                out.batch(input, b)
            }
            Err(e) => out.issue(Issue::new(drive, Reason::StageFailed, format!("{kind} failed: {e}"))),
        };
        if self.stage.flip {
            emit(Augment::copy(batch, "flip", |_, _| None), "flip");
        }
        if self.stage.reverse {
            emit(Augment::reversed(batch, false, 0), "reverse");
        }
    }

    fn on_drive_end(&mut self, drive: &DriveCtx, out: &mut Out) {
        self.release(drive, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{BooleanArray, Float64Array};
    use arrow::datatypes::{DataType, Field, Schema};
    use std::collections::HashMap;

    fn clip_batch() -> RecordBatch {
        let pixels = Field::new("pixels", DataType::FixedSizeBinary(12), false)
            .with_metadata(HashMap::from([("dashflow.shape".to_string(), "[2,2,3]".to_string())]));
        let schema = Arc::new(Schema::new(vec![
            pixels,
            Field::new("speed_kmh", DataType::Float64, true),
            Field::new("yaw_rate_dps", DataType::Float64, true),
            Field::new("lead_present", DataType::Boolean, true),
            Field::new("lead_distance_m", DataType::Float64, true),
            Field::new("clip_id", DataType::Utf8, false),
            Field::new("clip_frame", DataType::UInt32, false),
            Field::new("augmentation", DataType::Utf8, true),
            Field::new("origin_clip", DataType::Utf8, true),
        ]));
        let px: Vec<Vec<u8>> = (0..3u8).map(|f| (0..12u8).map(|b| f * 16 + b).collect()).collect();
        let cols: Vec<ArrayRef> = vec![
            Arc::new(FixedSizeBinaryArray::try_from_iter(px.into_iter()).unwrap()),
            Arc::new(Float64Array::from(vec![10.0, 11.0, 12.0])),
            Arc::new(Float64Array::from(vec![1.5, -2.0, 0.0])),
            Arc::new(BooleanArray::from(vec![true, true, false])),
            Arc::new(Float64Array::from(vec![Some(30.0), Some(29.0), None])),
            Arc::new(StringArray::from(vec!["c"; 3])),
            Arc::new(UInt32Array::from(vec![0, 1, 2])),
            arrow::array::new_null_array(&DataType::Utf8, 3),
            arrow::array::new_null_array(&DataType::Utf8, 3),
        ];
        RecordBatch::try_new(schema, cols).unwrap()
    }

    fn stage() -> Augment {
        let s = clip_batch().schema();
        Augment {
            ports: [Port::new("frames", TableKind::Selected, s.clone()), Port::new("clips", TableKind::Clips, s)],
            flip: true,
            reverse: true,
            splits: None,
            width: Some(2),
        }
    }

    #[test]
    fn flip_mirrors_pixels_and_negates_yaw_exactly() {
        let b = clip_batch();
        let f = stage().flipped(&b).unwrap();
        let px = f.column(0).as_fixed_size_binary();
        // Row [p0 p1] becomes [p1 p0], pixel bytes in order.
        assert_eq!(px.value(0), &[3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8]);
        let yaw = f.column_by_name("yaw_rate_dps").unwrap().as_primitive::<Float64Type>();
        assert_eq!(yaw.values().to_vec(), vec![-1.5, 2.0, -0.0]);
        assert_eq!(f.column_by_name("speed_kmh").unwrap(), b.column_by_name("speed_kmh").unwrap());
        assert_eq!(f.column_by_name("clip_id").unwrap().as_string::<i32>().value(0), "c_flip");
        assert_eq!(f.column_by_name("origin_clip").unwrap().as_string::<i32>().value(0), "c");
        // Twice is the original.
        assert_eq!(mirror(&mirror(b.column(0).as_fixed_size_binary(), 2), 2), *b.column(0).as_fixed_size_binary());
    }

    #[test]
    fn reverse_keeps_exactly_lead_present_and_distance() {
        let b = clip_batch();
        let r = Augment::reversed(&b, true, 3).unwrap();
        let px = r.column(0).as_fixed_size_binary();
        assert_eq!(px.value(0), b.column(0).as_fixed_size_binary().value(2));
        assert_eq!(r.column_by_name("speed_kmh").unwrap().null_count(), 3);
        assert_eq!(r.column_by_name("yaw_rate_dps").unwrap().null_count(), 3);
        let d = r.column_by_name("lead_distance_m").unwrap().as_primitive::<Float64Type>();
        assert_eq!(d.iter().collect::<Vec<_>>(), vec![None, Some(29.0), Some(30.0)]);
        let lp = r.column_by_name("lead_present").unwrap().as_boolean();
        assert_eq!(lp.iter().collect::<Vec<_>>(), vec![Some(false), Some(true), Some(true)]);
        let f = r.column_by_name("clip_frame").unwrap().as_primitive::<arrow::datatypes::UInt32Type>();
        assert_eq!(f.values().to_vec(), vec![0, 1, 2]);
    }

    /// A clip that comes in as several batches goes out the same, then its flipped parts, then
    /// its reversed parts (each clip's rows together), before the next clip; the reversal is
    /// the whole clip's, numbered from its last frame; the last clip's copies at the drive's end.
    #[test]
    fn a_clip_in_parts_is_copied_in_parts_after_its_last_frame() {
        let b = clip_batch();
        let next = Augment::copy(&b, "x", |_, _| None).unwrap();
        // Clip "c" in two parts (2 + 1 frames), then one part of clip "c_x".
        let next = RecordBatch::try_new(
            next.schema(),
            next.columns()
                .iter()
                .enumerate()
                .map(|(i, c)| if i >= 7 { arrow::array::new_null_array(c.data_type(), 3) } else { c.clone() })
                .collect(),
        )
        .unwrap();
        let batches = [(0, b.slice(0, 2)), (0, b.slice(2, 1)), (0, next)];
        let out = crate::stage::harness::Harness::new(&stage()).drive(&DriveCtx::new(0, "d", "."), &batches);
        let ids: Vec<(String, usize)> = out
            .batches
            .iter()
            .map(|(_, b)| (b.column_by_name("clip_id").unwrap().as_string::<i32>().value(0).to_string(), b.num_rows()))
            .collect();
        let want = [
            ("c", 2),
            ("c", 1),
            ("c_flip", 2),
            ("c_flip", 1),
            ("c_reverse", 1),
            ("c_reverse", 2),
            ("c_x", 3),
            ("c_x_flip", 3),
            ("c_x_reverse", 3),
        ];
        assert_eq!(ids, want.map(|(i, n)| (i.to_string(), n)));
        let whole = Augment::reversed(&b, true, 3).unwrap();
        let parts = arrow::compute::concat_batches(&whole.schema(), [&out.batches[4].1, &out.batches[5].1]).unwrap();
        assert_eq!(parts, whole, "the reversed parts are the reversal of the whole clip");
        let flipped = arrow::compute::concat_batches(&b.schema(), [&out.batches[2].1, &out.batches[3].1]).unwrap();
        assert_eq!(flipped, stage().flipped(&b).unwrap());
    }
}
