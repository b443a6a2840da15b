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

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, FixedSizeBinaryArray, RecordBatch, StringArray, UInt32Array};
use arrow::buffer::Buffer;
use arrow::datatypes::{Float64Type, SchemaRef};
use serde::Deserialize;

use super::StageKind;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::stage::{DriveCtx, InputMode, InputSlot, Instance, Issue, Operator, Out, Port, Reason, Stage, WorkerCtx};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "augment",
    inputs: &[
        InputSlot { name: "frames", tables: None, mode: InputMode::Streamed },
        InputSlot { name: "clips", tables: Some(&["clips"]), mode: InputMode::Streamed },
    ],
    parse,
    keys: super::keys_of::<AugmentSpec>,
};

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct AugmentSpec {
    /// Add each clip mirrored left to right, yaw rate negated.
    #[serde(default = "yes")]
    flip: bool,
    /// Add each clip in reverse frame order, only `lead_present` and `lead_distance_m` kept.
    #[serde(default = "yes")]
    reverse: bool,
    /// Augment only the clips of these splits (default: every clip).
    #[serde(default)]
    splits: Option<Vec<String>>,
}

fn yes() -> bool {
    true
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
            Port::new("frames", &frames.table, frames.schema.clone()),
            Port::new("clips", &clips.table, clips.schema.clone()),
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

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(self.clone()))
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

    fn reversed(batch: &RecordBatch, frames: bool) -> Result<RecordBatch, arrow::error::ArrowError> {
        let n = batch.num_rows();
        let order = UInt32Array::from_iter_values((0..n as u32).rev());
        // A frames batch is one whole clip: reverse its rows. A clips row stays as it is.
        let b = if frames { arrow::compute::take_record_batch(batch, &order)? } else { batch.clone() };
        Self::copy(&b, "reverse", |name, c| {
            if name == "clip_frame" {
                return Some(Arc::new(UInt32Array::from_iter_values(0..n as u32)));
            }
            let label = name.strip_suffix("_nearest_ns").unwrap_or(name);
            (frames && REVERSE_NULLS.contains(&label)).then(|| arrow::array::new_null_array(c.data_type(), n))
        })
    }
}

impl Operator for Augment {
    fn on_batch(&mut self, drive: &DriveCtx, input: usize, batch: &RecordBatch, out: &mut Out) {
        out.batch(input, batch.clone());
        if batch.num_rows() == 0 || !self.wanted(batch) {
            return;
        }
        let frames = input == 0;
        let mut emit = |r: Result<RecordBatch, arrow::error::ArrowError>, kind: &str| match r {
            Ok(b) => {
                if !frames {
                    out.stat(format!("clips/{kind}"), b.num_rows() as i64);
                }
                out.batch(input, b)
            }
            Err(e) => out.issue(Issue::new(drive, Reason::StageFailed, format!("{kind} failed: {e}"))),
        };
        if self.flip {
            emit(if frames { self.flipped(batch) } else { Self::copy(batch, "flip", |_, _| None) }, "flip");
        }
        if self.reverse {
            emit(Self::reversed(batch, frames), "reverse");
        }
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
            ports: [Port::new("frames", "f", s.clone()), Port::new("clips", "clips", s)],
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
        let r = Augment::reversed(&b, true).unwrap();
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
}
