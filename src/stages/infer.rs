//! `infer`: an ONNX model (through ONNX Runtime, see [`crate::infer`]) over each frame, or over
//! each clip, of its input; its outputs become columns beside the input's.
//!
//! ```yaml
//! - id: encode
//!   type: infer
//!   input: clip.frames
//!   model: models/encoder.onnx
//!   name: cnn                   # names the model in statistics (default: the file's stem)
//!   runtime: /opt/ort/libonnxruntime.so.1.31.1  # default: ORT_DYLIB_PATH, python3's wheel
//!   provider: cpu               # or cuda
//!   threads: 2                  # intra-op threads (default: this worker's share of the cores)
//!   batch: 16                   # frames per run, gathered across record batches
//!   feed:                       # the model's input: the contract it was trained with
//!     name: image
//!     from: pixels              # a column: decoded RGB pixels, or a float list (latents)
//!     layout: NCHW              # NCHW, NHWC, NC (a vector per frame); BTC, BTCHW, BTHWC (clips)
//!     color: rgb                # or bgr
//!     scale: 0.00392156862745098  # 1/255
//!     mean: [0.485, 0.456, 0.406]
//!     std: [0.229, 0.224, 0.225]
//!   outputs:
//!     latent: { column: latent }  # a fixed-size list of floats per frame
//!   drop: [pixels]              # input columns not passed on
//! - id: gru
//!   type: infer
//!   input: encode
//!   model: models/head_gru.onnx
//!   feed: { name: latents, from: latent, layout: BTC }
//!   group_by: clip_id           # sequence layouts: the rows of one clip make one [1, T, C] input
//!   outputs:                    # a float column per element of the last dimension
//!     attributes: { prefix: gru_, columns: [speed_kmh, yaw_rate_dps, lead_present_logit, lead_distance_m, lead_rel_speed_kmh] }
//! ```
//!
//! When the pipeline is validated the model is opened and its input and outputs are checked
//! against the contract and against the input's schema; a mismatch lists what the model has.
//! Each worker opens its own session. Frames are gathered into runs of `batch` across record
//! batches, and the last partial run is flushed at the drive's end; every input batch comes out
//! whole, in order, with its outputs. In a sequence layout, clips of the same length are run
//! `batch` at a time. A row whose input is null gets null outputs.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{Array, ArrayRef, AsArray, FixedSizeListArray, Float32Array, RecordBatch};
use arrow::buffer::NullBuffer;
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use serde::Deserialize;

use super::StageKind;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::infer::prep::{Color, Layout, Normalize};
use crate::infer::{self, Model, Provider, Runtime, TensorInfo};
use crate::stage::{
    Counter, DriveCtx, InputSlot, Instance, Issue, Operator, Out, Port, Reason, Report, Stage, StageCounts, WorkerCtx,
};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "infer",
    inputs: &[InputSlot::ANY],
    parse,
    keys: super::keys_of::<InferSpec>,
    counters: &[&MODEL_FRAMES, &MODEL_US],
};

/// Frames run through the model (part `[model name]`).
pub static MODEL_FRAMES: Counter = Counter { name: "model_frames", about: "frames run through the model" };
/// Microseconds spent in the model, summed over workers (part `[model name]`).
pub static MODEL_US: Counter = Counter { name: "model_us", about: "microseconds spent in the model" };

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct InferSpec {
    /// The ONNX model file.
    model: PathBuf,
    /// The model's name in statistics (default: the file's stem).
    #[serde(default)]
    name: Option<String>,
    /// The ONNX Runtime library (default: `ORT_DYLIB_PATH`, then the wheel `python3` imports, then /usr/local/lib, /usr/lib).
    #[serde(default)]
    runtime: Option<PathBuf>,
    /// `cpu` or `cuda`.
    #[serde(default = "cpu")]
    provider: Provider,
    /// Intra-op threads (default: this worker's share of the cores).
    #[serde(default)]
    threads: Option<usize>,
    /// Frames (or clips) per run, gathered across record batches.
    #[serde(default = "default_batch")]
    batch: usize,
    /// The model's input: the contract it was trained with.
    feed: Feed,
    /// Model output name to the columns it becomes.
    outputs: BTreeMap<String, OutputSpec>,
    /// Input columns not passed on.
    #[serde(default)]
    drop: Vec<String>,
    /// In the clip layouts, the column whose rows make one clip.
    #[serde(default = "default_group")]
    group_by: String,
}

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct Feed {
    /// The model's input name.
    name: String,
    /// The column fed: decoded RGB pixels, or a float list (latents).
    from: String,
    /// `NCHW`, `NHWC`, `NC` (a vector per frame); `BTC`, `BTCHW`, `BTHWC` (clips).
    layout: Layout,
    /// `rgb` or `bgr`.
    #[serde(default = "rgb")]
    color: Color,
    /// Pixels are multiplied by this (1/255 for [0, 1]).
    #[serde(default = "default_scale")]
    scale: f32,
    /// Per channel, subtracted after `scale`.
    #[serde(default)]
    mean: Option<[f32; 3]>,
    /// Per channel, divided by after `mean`.
    #[serde(default)]
    std: Option<[f32; 3]>,
}

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "ModelOutput")]
struct OutputSpec {
    /// One fixed-size list column of floats.
    #[serde(default)]
    column: Option<String>,
    /// One float column per element of the last dimension, named `prefix` + each name.
    #[serde(default)]
    columns: Option<Vec<String>>,
    /// Prefix of the `columns`.
    #[serde(default)]
    prefix: String,
}

fn cpu() -> Provider {
    Provider::Cpu
}
fn default_batch() -> usize {
    16
}
fn default_group() -> String {
    "clip_id".into()
}
fn rgb() -> Color {
    Color::Rgb
}
fn default_scale() -> f32 {
    1.0 / 255.0
}

/// Where one model output goes.
#[derive(Debug, Clone)]
struct OutPlan {
    /// The model's output name.
    name: String,
    /// Values per frame.
    per_row: usize,
    /// One list column (`column`), or one float column per value (`columns`).
    columns: Vec<String>,
    list: bool,
}

/// The validated stage.
#[derive(Debug, Clone)]
pub struct Infer {
    name: String,
    model: PathBuf,
    runtime: &'static Runtime,
    provider: Provider,
    threads: Option<usize>,
    batch: usize,
    input: String,
    layout: Layout,
    from: String,
    /// A frame's input: `[H, W, 3]` for pixels, `[C]` for a vector.
    item: Vec<usize>,
    norm: Option<Arc<Normalize>>,
    /// The model's batch dimension, where it is fixed (the last run is padded to it).
    fixed_batch: Option<usize>,
    outputs: Vec<OutPlan>,
    /// Input columns passed on, by index.
    keep: Vec<usize>,
    group_by: Option<String>,
    ports: [Port; 1],
}

// long: the stage's keys checked in their order against the model it opens (feed, outputs,
// runtime, provider), each check recording its problem at its key.
fn parse(node: &Node, ctx: &mut Ctx<'_>, inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: InferSpec = stage_config(node, ctx.problems)?;
    let input = inputs.first()?;
    let model_pos = super::pos_of(node, "model");
    let path = ctx.resolve(&spec.model);
    let runtime = match infer::runtime(spec.runtime.as_ref().map(|p| ctx.resolve(p)).as_deref()) {
        Ok(rt) => rt,
        Err(e) => {
            ctx.problems.at(super::pos_of(node, if spec.runtime.is_some() { "runtime" } else { "model" }), e);
            return None;
        }
    };
    if !ctx.problems.require_path(model_pos, "model", &path, false) {
        return None;
    }
    let model = match Model::open(runtime, &path, 1, spec.provider) {
        Ok(m) => m,
        Err(e) => {
            ctx.problems.at(model_pos, e);
            return None;
        }
    };
    let mut check = Check { ctx, node, model: &model, ok: true };
    let item = check.feed(&spec, &input.schema);
    let outputs = check.outputs(&spec);
    if spec.batch == 0 {
        check.fail("batch", "`batch` must be at least 1".into());
    }
    if spec.threads == Some(0) {
        check.fail("threads", "`threads` must be at least 1".into());
    }
    let group_by = spec.feed.layout.is_sequence().then(|| spec.group_by.clone());
    if let Some(g) = &group_by
        && !matches!(input.schema.field_with_name(g).map(|f| f.data_type().clone()), Ok(DataType::Utf8))
    {
        check.fail(
            "group_by",
            format!(
                "input `{}` has no text column `{g}` to group clips by (a `clip` stage's frames have `clip_id`)",
                input.name
            ),
        );
    }
    let fixed_batch = check.fixed_batch(&spec);
    let keep = check.kept(&spec, &input.schema, &outputs);
    let (ok, item) = (check.ok, item?);
    if !ok {
        return None;
    }
    let name = spec
        .name
        .clone()
        .unwrap_or_else(|| path.file_stem().map_or("model".into(), |s| s.to_string_lossy().into_owned()));
    let schema = output_schema(&input.schema, &keep, &outputs, &name);
    let norm = spec.feed.layout.is_image().then(|| {
        Arc::new(Normalize::new(
            spec.feed.color,
            spec.feed.scale,
            spec.feed.mean.unwrap_or([0.0; 3]),
            spec.feed.std.unwrap_or([1.0; 3]),
        ))
    });
    Some(Arc::new(Infer {
        name,
        model: path,
        runtime,
        provider: spec.provider,
        threads: spec.threads,
        batch: spec.batch,
        input: spec.feed.name.clone(),
        layout: spec.feed.layout,
        from: spec.feed.from.clone(),
        item,
        norm,
        fixed_batch,
        outputs,
        keep,
        group_by,
        ports: [Port::new("frames", input.table, schema)],
    }))
}

/// Checks a contract against the opened model and the input's schema.
struct Check<'a, 'c, 'p> {
    ctx: &'a mut Ctx<'c>,
    node: &'p Node,
    model: &'a Model,
    ok: bool,
}

impl Check<'_, '_, '_> {
    fn fail(&mut self, key: &str, message: String) {
        self.ctx.problems.at(super::pos_of(self.node, key), message);
        self.ok = false;
    }

    fn has(&self) -> String {
        format!(
            "model `{}` has inputs {}; outputs {}",
            self.model.path.display(),
            infer::list(&self.model.inputs),
            infer::list(&self.model.outputs)
        )
    }

    /// The feed's per-frame item shape from the input column, checked against the model's input.
    fn feed(&mut self, spec: &InferSpec, schema: &Schema) -> Option<Vec<usize>> {
        let feed = &spec.feed;
        let item = match schema.field_with_name(&feed.from) {
            Err(_) => {
                let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
                self.fail(
                    "feed",
                    format!(
                        "the input has no column `{}` to feed the model; it has {}",
                        feed.from,
                        crate::config::de::list(&names)
                    ),
                );
                return None;
            }
            Ok(f) => column_item(f, feed.layout.is_image()),
        };
        let Some(item) = item else {
            let want = if feed.layout.is_image() {
                "decoded RGB pixels (`encoding: tensor`, with `dashflow.shape`)"
            } else {
                "a fixed-size list of float32"
            };
            self.fail(
                "feed",
                format!("column `{}` is not {want}, which layout {} needs", feed.from, feed.layout.name()),
            );
            return None;
        };
        let Some(model_in) = self.model.input(&feed.name).cloned() else {
            let has = self.has();
            self.fail("feed", format!("the model has no input `{}`: {has}", feed.name));
            return None;
        };
        if model_in.dtype != "f32" {
            let has = self.has();
            self.fail("feed", format!("input {model_in} is not float32 (dashflow feeds f32): {has}"));
        }
        let want = feed.layout.shape(0, 0, &item);
        let lead = if feed.layout.is_sequence() { 2 } else { 1 };
        let fits = model_in.shape.len() == want.len()
            && model_in.shape.iter().zip(&want).skip(lead).all(|(&m, &w)| m < 0 || m as usize == w);
        if !fits {
            let dims: Vec<String> =
                want.iter().enumerate().map(|(i, d)| if i < lead { "?".into() } else { d.to_string() }).collect();
            let has = self.has();
            self.fail(
                "feed",
                format!(
                    "layout {} of `{}` makes [{}], which input {model_in} does not take: {has}",
                    feed.layout.name(),
                    feed.from,
                    dims.join(", ")
                ),
            );
        }
        if spec.feed.mean.is_some_and(|m| m.iter().any(|v| !v.is_finite()))
            || spec.feed.std.is_some_and(|s| s.iter().any(|v| !super::positive(*v as f64)))
        {
            self.fail("feed", "`mean` must be finite and `std` above zero".into());
        }
        if !feed.layout.is_image() && (feed.mean.is_some() || feed.std.is_some()) {
            self.fail(
                "feed",
                format!("`mean` and `std` apply to pixels; layout {} feeds a vector as it is", feed.layout.name()),
            );
        }
        Some(item)
    }

    fn outputs(&mut self, spec: &InferSpec) -> Vec<OutPlan> {
        let lead = if spec.feed.layout.is_sequence() { 2 } else { 1 };
        let mut plans = Vec::new();
        if spec.outputs.is_empty() {
            let has = self.has();
            self.fail("outputs", format!("`outputs` maps none of the model's outputs to a column: {has}"));
        }
        for (name, o) in &spec.outputs {
            let Some(info) = self.model.output(name).cloned() else {
                let has = self.has();
                self.fail("outputs", format!("the model has no output `{name}`: {has}"));
                continue;
            };
            let Some(per_row) = per_row(&info, lead) else {
                let has = self.has();
                self.fail(
                    "outputs",
                    format!("output {info} has no fixed size per frame after its first {lead} dimension(s): {has}"),
                );
                continue;
            };
            if info.dtype != "f32" {
                self.fail("outputs", format!("output {info} is not float32"));
            }
            let (columns, list) = match (&o.column, &o.columns) {
                (Some(c), None) => (vec![format!("{}{c}", o.prefix)], true),
                (None, Some(cs)) if cs.len() == per_row => {
                    (cs.iter().map(|c| format!("{}{c}", o.prefix)).collect(), false)
                }
                (None, Some(cs)) => {
                    self.fail(
                        "outputs",
                        format!("output {info} gives {per_row} values per frame; `columns` names {}", cs.len()),
                    );
                    continue;
                }
                _ => {
                    self.fail(
                        "outputs",
                        format!(
                            "output `{name}`: give either `column` (a list column) or `columns` (a column per value)"
                        ),
                    );
                    continue;
                }
            };
            plans.push(OutPlan { name: name.clone(), per_row, columns, list });
        }
        plans
    }

    fn fixed_batch(&mut self, spec: &InferSpec) -> Option<usize> {
        let dim = *self.model.input(&spec.feed.name)?.shape.first()?;
        if dim <= 0 {
            return None;
        }
        if dim as usize == spec.batch {
            return Some(dim as usize);
        }
        let what = if spec.feed.layout.is_sequence() { "clips" } else { "frames" };
        self.fail("batch", format!("the model's batch dimension is fixed at {dim} {what}: set `batch: {dim}`"));
        None
    }

    fn kept(&mut self, spec: &InferSpec, schema: &Schema, outputs: &[OutPlan]) -> Vec<usize> {
        for d in &spec.drop {
            if schema.field_with_name(d).is_err() {
                self.fail("drop", format!("`drop` names `{d}`, which the input does not have"));
            }
        }
        if spec.drop.contains(&spec.group_by) && spec.feed.layout.is_sequence() {
            self.fail("drop", format!("`{}` groups the clips and cannot be dropped", spec.group_by));
        }
        let keep: Vec<usize> =
            (0..schema.fields().len()).filter(|&i| !spec.drop.contains(schema.field(i).name())).collect();
        for col in outputs.iter().flat_map(|o| &o.columns) {
            if keep.iter().any(|&i| schema.field(i).name() == col) {
                self.fail("outputs", format!("column `{col}` is in the input already: set a `prefix` or another name"));
            }
        }
        keep
    }
}

/// The per-frame item a column holds: `[H, W, 3]` for pixels, `[C]` for a float list.
fn column_item(f: &Field, image: bool) -> Option<Vec<usize>> {
    match f.data_type() {
        DataType::FixedSizeBinary(_) if image => {
            let v: Vec<usize> = serde_json::from_str(f.metadata().get("dashflow.shape")?).ok()?;
            matches!(v[..], [_, _, 3]).then_some(v)
        }
        DataType::FixedSizeList(inner, n) if !image && *n > 0 && inner.data_type() == &DataType::Float32 => {
            Some(vec![*n as usize])
        }
        _ => None,
    }
}

/// Values per frame of an output: the product of its dimensions after the first `lead`.
fn per_row(info: &TensorInfo, lead: usize) -> Option<usize> {
    if info.shape.len() < lead {
        return None;
    }
    info.shape[lead..].iter().try_fold(1usize, |acc, &d| (d > 0).then(|| acc * d as usize))
}

fn output_schema(input: &Schema, keep: &[usize], outputs: &[OutPlan], model: &str) -> SchemaRef {
    let mut fields: Vec<Field> = keep.iter().map(|&i| input.field(i).clone()).collect();
    let meta: HashMap<String, String> = [("dashflow.model".to_string(), model.to_string())].into();
    for o in outputs {
        for c in &o.columns {
            let dt = if o.list {
                DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, false)), o.per_row as i32)
            } else {
                DataType::Float32
            };
            fields.push(Field::new(c, dt, true).with_metadata(meta.clone()));
        }
    }
    Arc::new(Schema::new_with_metadata(fields, input.metadata().clone()))
}

impl Stage for Infer {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn report(&self, c: &StageCounts<'_>) -> Report {
        let mut r = Report::default();
        let mut models = serde_json::Map::new();
        for (model, frames) in c.by(&MODEL_FRAMES) {
            let secs = c.by(&MODEL_US).filter(|(m, _)| *m == model).map(|(_, us)| us).sum::<i64>() as f64 / 1e6;
            let rate = if secs > 0.0 { frames as f64 / secs } else { 0.0 };
            r.line(format!(
                "inference:   {model}: {frames} frames, {secs:.2} s in the model ({rate:.0} frames/s of model time)"
            ));
            models.insert(model.to_string(), serde_json::json!({"frames": frames, "model_s": secs}));
        }
        r.field("inference", models);
        r
    }

    fn instantiate(&self, worker: &WorkerCtx) -> Instance {
        let threads = self.threads.unwrap_or_else(|| worker.core_share());
        let model = Model::open(self.runtime, &self.model, threads, self.provider);
        let wanted = self.outputs.iter().map(|o| o.name.clone()).collect();
        Instance::Operator(Box::new(InferOp { stage: self.clone(), model, wanted, drives: HashMap::new() }))
    }
}

/// Rows waiting for their outputs: whole input batches, and the model input of the rows not run.
#[derive(Default)]
struct DriveState {
    /// Input batches (kept columns) in order, each with the nulls of its fed column.
    queue: VecDeque<(RecordBatch, Option<NullBuffer>)>,
    /// Outputs of the first rows of `queue`, per model output.
    done: Vec<Vec<f32>>,
    done_rows: usize,
    /// Model input of the rows after those (frame layouts), or of the pending clips.
    input: Vec<f32>,
    /// Sequence layouts: the clips in `input`, as (group value, frames).
    clips: Vec<(String, usize)>,
    /// Frames whose run failed, and the first failure: one quarantine row at the drive's end.
    failed: Option<(usize, String)>,
}

struct InferOp {
    stage: Infer,
    model: Result<Model, String>,
    wanted: Vec<String>,
    drives: HashMap<u64, DriveState>,
}

impl InferOp {
    /// Model input values per frame.
    fn per_frame(&self) -> usize {
        self.stage.item.iter().product()
    }

    /// Appends the model input of each row of `batch` (zeros for a null one).
    fn append_input(&self, batch: &RecordBatch, st: &mut DriveState) -> Option<NullBuffer> {
        let col = batch.column_by_name(&self.stage.from).expect("validated");
        let per = self.per_frame();
        for i in 0..batch.num_rows() {
            if col.is_null(i) {
                st.input.resize(st.input.len() + per, 0.0);
            } else if let Some(norm) = &self.stage.norm {
                let px = col.as_fixed_size_binary().value(i);
                if self.stage.layout.planar() {
                    norm.planar(px, &mut st.input)
                } else {
                    norm.interleaved(px, &mut st.input)
                }
            } else {
                let list = col.as_fixed_size_list();
                st.input.extend_from_slice(list.value(i).as_primitive::<arrow::datatypes::Float32Type>().values());
            }
        }
        col.logical_nulls()
    }

    /// Runs the model on `rows` frames (or `rows` clips of `t` frames) of `st.input`,
    /// appending the outputs to `st.done`; a failure fills them with NaN (nulled later) and
    /// is reported.
    fn run(&mut self, st: &mut DriveState, rows: usize, t: usize, out: &mut Out) {
        let per = self.per_frame();
        let frames = if t == 0 { rows } else { rows * t };
        let mut values: Vec<f32> = st.input.drain(..frames * per).collect();
        let mut n = rows;
        if let Some(fixed) = self.stage.fixed_batch.filter(|&f| f > rows) {
            values.resize(fixed * per * t.max(1), 0.0);
            n = fixed;
        }
        let shape = self.stage.layout.shape(n, t, &self.stage.item);
        let started = Instant::now();
        let result = match &mut self.model {
            Ok(m) => m.run(&self.stage.input, &shape, values, &self.wanted),
            Err(e) => Err(e.clone()),
        };
        out.count_in(&MODEL_US, &[&self.stage.name], started.elapsed().as_micros() as i64);
        out.count_in(&MODEL_FRAMES, &[&self.stage.name], frames as i64);
        st.done.resize(self.stage.outputs.len(), Vec::new());
        for (k, plan) in self.stage.outputs.iter().enumerate() {
            let want = frames * plan.per_row;
            match &result {
                Ok(outs) if outs[k].values.len() >= want => st.done[k].extend_from_slice(&outs[k].values[..want]),
                _ => {
                    let d = &mut st.done[k];
                    d.resize(d.len() + want, f32::NAN)
                }
            }
        }
        let failure = match &result {
            Err(e) => Some(e.clone()),
            Ok(outs) => outs
                .iter()
                .zip(&self.stage.outputs)
                .find(|(o, p)| o.values.len() < frames * p.per_row)
                .map(|(o, _)| format!("output `{}` of shape {:?} is short for {frames} frames", o.name, o.shape)),
        };
        if let Some(why) = failure {
            let f = st.failed.get_or_insert((0, why));
            f.0 += frames;
        }
        st.done_rows += frames;
    }

    /// Emits every queued batch whose rows all have their outputs.
    fn emit_done(&self, drive: &DriveCtx, st: &mut DriveState, out: &mut Out) {
        while st.queue.front().is_some_and(|(b, _)| b.num_rows() <= st.done_rows) {
            let (batch, nulls) = st.queue.pop_front().expect("checked");
            let n = batch.num_rows();
            let mut cols: Vec<ArrayRef> = batch.columns().to_vec();
            for (k, plan) in self.stage.outputs.iter().enumerate() {
                let values: Vec<f32> = st.done[k].drain(..n * plan.per_row).collect();
                cols.extend(output_columns(plan, values, n, nulls.as_ref()));
            }
            st.done_rows -= n;
            match RecordBatch::try_new(self.stage.ports[0].schema.clone(), cols) {
                Ok(b) => out.batch(0, b),
                Err(e) => out.issue(Issue::new(drive, Reason::StageFailed, format!("{n} rows lost: {e}"))),
            }
        }
    }

    /// Sequence layouts: runs the pending clips (all of one length).
    fn run_clips(&mut self, st: &mut DriveState, out: &mut Out) {
        if let Some(&(_, t)) = st.clips.first() {
            let b = st.clips.len();
            self.run(st, b, t, out);
            st.clips.clear();
        }
    }
}

/// A model output's columns for `n` rows; rows whose input was null, or whose run failed
/// (NaN), are null.
fn output_columns(plan: &OutPlan, values: Vec<f32>, n: usize, nulls: Option<&NullBuffer>) -> Vec<ArrayRef> {
    let valid: Vec<bool> =
        (0..n).map(|i| nulls.is_none_or(|b| b.is_valid(i)) && !values[i * plan.per_row].is_nan()).collect();
    let row_nulls = valid.contains(&false).then(|| NullBuffer::from(valid));
    if plan.list {
        let field = Arc::new(Field::new("item", DataType::Float32, false));
        let list = FixedSizeListArray::new(field, plan.per_row as i32, Arc::new(Float32Array::from(values)), row_nulls);
        return vec![Arc::new(list)];
    }
    (0..plan.per_row)
        .map(|k| {
            let col: Vec<f32> = (0..n).map(|i| values[i * plan.per_row + k]).collect();
            Arc::new(Float32Array::new(col.into(), row_nulls.clone())) as ArrayRef
        })
        .collect()
}

impl Operator for InferOp {
    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, out: &mut Out) {
        if batch.num_rows() == 0 {
            return;
        }
        let mut st = self.drives.remove(&drive.seq).unwrap_or_default();
        let kept = batch.project(&self.stage.keep).expect("validated indices");
        if let Some(group) = self.stage.group_by.clone() {
            self.clip_rows(&mut st, batch, &kept, &group, out);
        } else {
            let nulls = self.append_input(batch, &mut st);
            st.queue.push_back((kept, nulls));
            while st.input.len() >= self.stage.batch * self.per_frame() {
                self.run(&mut st, self.stage.batch, 0, out);
            }
        }
        self.emit_done(drive, &mut st, out);
        self.drives.insert(drive.seq, st);
    }

    fn on_drive_end(&mut self, drive: &DriveCtx, out: &mut Out) {
        let Some(mut st) = self.drives.remove(&drive.seq) else { return };
        if self.stage.group_by.is_some() {
            if !st.clips.is_empty() {
                self.settle(&mut st, out);
            }
            self.run_clips(&mut st, out);
        } else if !st.input.is_empty() {
            let rows = st.input.len() / self.per_frame();
            self.run(&mut st, rows, 0, out);
        }
        self.emit_done(drive, &mut st, out);
        if let Some((frames, first)) = st.failed {
            let message = format!(
                "{frames} frames got null outputs from model `{}`; the first failure: {first}",
                self.stage.name
            );
            out.issue(Issue::new(drive, Reason::StageFailed, message).file(&self.stage.model));
        }
    }
}

impl InferOp {
    /// Sequence layouts: adds a batch's rows to the clips they belong to. A clip is complete
    /// when a row of another clip comes (a `clip` stage sends each clip as one batch) or the
    /// drive ends; complete clips of one length are run together, `batch` at a time.
    fn clip_rows(&mut self, st: &mut DriveState, batch: &RecordBatch, kept: &RecordBatch, group: &str, out: &mut Out) {
        let ids = batch.column_by_name(group).expect("validated").as_string::<i32>();
        let id_at = |i: usize| if ids.is_valid(i) { ids.value(i) } else { "" };
        let mut start = 0;
        while start < batch.num_rows() {
            let id = id_at(start);
            let end = (start + 1..batch.num_rows()).find(|&i| id_at(i) != id).unwrap_or(batch.num_rows());
            let continues = st.clips.last().is_some_and(|(g, _)| g == id);
            if !continues && !st.clips.is_empty() {
                self.settle(st, out);
            }
            let nulls = self.append_input(&batch.slice(start, end - start), st);
            st.queue.push_back((kept.slice(start, end - start), nulls));
            match st.clips.last_mut() {
                Some((g, t)) if g == id => *t += end - start,
                _ => st.clips.push((id.to_string(), end - start)),
            }
            start = end;
        }
    }

    /// The newest pending clip is complete. The ones before it share a length: run them first
    /// when its length differs, and run all when `batch` are pending.
    fn settle(&mut self, st: &mut DriveState, out: &mut Out) {
        let n = st.clips.len();
        if n >= 2 && st.clips[n - 1].1 != st.clips[0].1 {
            let last = st.clips.pop().expect("two");
            self.run_clips(st, out);
            st.clips.push(last);
        }
        if st.clips.len() >= self.stage.batch {
            self.run_clips(st, out);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::schema::TableKind;
    use crate::stage::harness::{Harness, stat_in};
    use arrow::array::{FixedSizeBinaryArray, StringArray};
    use std::path::Path;

    /// ONNX Runtime, or `None` (skip) in a checkout without it; CI always has it.
    fn have_runtime() -> bool {
        match infer::runtime(None) {
            Ok(_) => true,
            Err(e) if std::env::var_os("CI").is_none() => {
                eprintln!("skipping: {e}");
                false
            }
            Err(e) => panic!("CI is set but {e}"),
        }
    }

    fn fixture(name: &str) -> String {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/models").join(name).display().to_string()
    }

    fn build(yaml: &str, input: Schema) -> Result<Arc<dyn Stage>, Vec<String>> {
        let node = crate::config::yaml::parse(yaml).unwrap().unwrap();
        let port = Port::new("frames", TableKind::ClipFrames, Arc::new(input));
        let (stage, problems) = crate::config::with_test_ctx(serde_json::json!({"path": "."}), Path::new("."), |ctx| {
            parse(&node, ctx, &[&port])
        });
        stage.ok_or(problems)
    }

    fn pixel_schema() -> Schema {
        let px = Field::new("pixels", DataType::FixedSizeBinary(12), true)
            .with_metadata(HashMap::from([("dashflow.shape".to_string(), "[2,2,3]".to_string())]));
        Schema::new(vec![Field::new("n", DataType::UInt32, false), px])
    }

    /// `rows` 2 x 2 frames; frame `i` has every byte `i * 10 + channel`, or is null.
    fn pixel_batch(first: u32, rows: u32, null: Option<u32>) -> RecordBatch {
        let px = (first..first + rows)
            .map(|i| (Some(i) != null).then(|| (0..12).map(|k| (i * 10 + k % 3) as u8).collect::<Vec<u8>>()));
        let px = FixedSizeBinaryArray::try_from_sparse_iter_with_size(px, 12).unwrap();
        let n = arrow::array::UInt32Array::from_iter_values(first..first + rows);
        RecordBatch::try_new(Arc::new(pixel_schema()), vec![Arc::new(n), Arc::new(px)]).unwrap()
    }

    #[test]
    fn frames_are_batched_across_record_batches_and_come_out_whole_in_order() {
        if !have_runtime() {
            return;
        }
        let yaml = format!(
            "id: m\ntype: infer\nmodel: {}\nbatch: 4\nfeed: {{ name: image, from: pixels, layout: NCHW, scale: 1.0, mean: [0, 1, 2], std: [1, 1, 2] }}\noutputs:\n  mean: {{ prefix: m_, columns: [r, g, b] }}\ndrop: [pixels]\n",
            fixture("tiny_mean.onnx")
        );
        let stage = build(&yaml, pixel_schema()).unwrap();
        let mut h = Harness::new(stage.as_ref());
        let d = DriveCtx::new(0, "d", "/x");
        let batches = [(0, pixel_batch(0, 5, None)), (0, pixel_batch(5, 7, Some(9))), (0, pixel_batch(12, 3, None))];
        let mut first = h.start(&d);
        let o = h.batch(&d, 0, &batches[0].1);
        assert_eq!(o.batches.len(), 0, "5 rows, 4 run: the batch waits for its fifth");
        crate::stage::harness::merge(&mut first, o);
        for (i, b) in &batches[1..] {
            crate::stage::harness::merge(&mut first, h.batch(&d, *i, b));
        }
        crate::stage::harness::merge(&mut first, h.end(&d));
        let out = first;
        assert!(out.issues.is_empty(), "{:?}", out.issues);
        let sizes: Vec<usize> = out.batches.iter().map(|(_, b)| b.num_rows()).collect();
        assert_eq!(sizes, [5, 7, 3], "every input batch whole, in order");
        assert_eq!(stat_in(&out, &MODEL_FRAMES, &["tiny_mean"]), 15);
        let mut n = 0u32;
        for (_, b) in &out.batches {
            assert!(b.column_by_name("pixels").is_none(), "dropped");
            let [r, g, bl] = ["m_r", "m_g", "m_b"]
                .map(|c| b.column_by_name(c).unwrap().as_primitive::<arrow::datatypes::Float32Type>().clone());
            for row in 0..b.num_rows() {
                if n == 9 {
                    assert!(r.is_null(row) && g.is_null(row), "a null frame gets null outputs");
                } else {
                    let v = (n * 10) as f32;
                    assert_eq!(
                        (r.value(row), g.value(row), bl.value(row)),
                        (v, v + 1.0 - 1.0, (v + 2.0 - 2.0) / 2.0),
                        "frame {n}"
                    );
                }
                n += 1;
            }
        }
    }

    fn latent_batch(clips: &[(&str, usize)]) -> RecordBatch {
        let ids: Vec<&str> = clips.iter().flat_map(|(c, n)| std::iter::repeat_n(*c, *n)).collect();
        let values: Vec<f32> = (0..ids.len()).flat_map(|i| [1.0, i as f32]).collect();
        let field = Arc::new(Field::new("item", DataType::Float32, false));
        let list = FixedSizeListArray::new(field, 2, Arc::new(Float32Array::from(values)), None);
        let schema = Schema::new(vec![
            Field::new("clip_id", DataType::Utf8, false),
            Field::new("latent", list.data_type().clone(), false),
        ]);
        RecordBatch::try_new(Arc::new(schema), vec![Arc::new(StringArray::from(ids)), Arc::new(list)]).unwrap()
    }

    #[test]
    fn a_sequence_model_sees_each_clip_alone_clips_of_one_length_run_together() {
        if !have_runtime() {
            return;
        }
        let yaml = format!(
            "id: s\ntype: infer\nmodel: {}\nbatch: 2\nfeed: {{ name: latents, from: latent, layout: BTC }}\noutputs:\n  sums: {{ columns: [count, total] }}\n",
            fixture("tiny_cumsum.onnx")
        );
        let clips = [("a", 3), ("b", 3), ("c", 3), ("d", 2), ("e", 3)];
        let stage = build(&yaml, latent_batch(&clips).schema().as_ref().clone()).unwrap();
        let mut h = Harness::new(stage.as_ref());
        let d = DriveCtx::new(0, "d", "/x");
        // Clip `b` split over two record batches, the others one batch each.
        let all = latent_batch(&clips);
        let parts =
            [all.slice(0, 3), all.slice(3, 1), all.slice(4, 2), all.slice(6, 3), all.slice(9, 2), all.slice(11, 3)];
        let out = h.drive(&d, &parts.iter().map(|b| (0, b.clone())).collect::<Vec<_>>());
        assert!(out.issues.is_empty(), "{:?}", out.issues);
        let rows: usize = out.batches.iter().map(|(_, b)| b.num_rows()).sum();
        assert_eq!(rows, 14);
        let (mut count, mut total, mut ids) = (Vec::new(), Vec::new(), Vec::new());
        for (_, b) in &out.batches {
            let f = |c: &str| {
                b.column_by_name(c).unwrap().as_primitive::<arrow::datatypes::Float32Type>().values().to_vec()
            };
            count.extend(f("count"));
            total.extend(f("total"));
            ids.extend(b.column_by_name("clip_id").unwrap().as_string::<i32>().iter().map(|s| s.unwrap().to_string()));
        }
        // The running count restarts with each clip: no clip sees another's rows.
        assert_eq!(count, [1., 2., 3., 1., 2., 3., 1., 2., 3., 1., 2., 1., 2., 3.]);
        assert_eq!(&total[..3], &[0., 1., 3.]);
        assert_eq!(&total[3..6], &[3., 7., 12.], "clip b, rows 3 to 5, across two batches");
        assert_eq!(ids.iter().filter(|i| *i == "d").count(), 2);
        // a and b share a run, c runs alone (d's length differs), d alone, e alone at the end.
        assert_eq!(stat_in(&out, &MODEL_FRAMES, &["tiny_cumsum"]), 14);
    }

    #[test]
    fn a_clip_of_images_is_one_input_in_the_clip_layout() {
        if !have_runtime() {
            return;
        }
        let yaml = format!(
            "id: c\ntype: infer\nmodel: {}\nfeed: {{ name: clips, from: pixels, layout: BTCHW, scale: 1.0 }}\noutputs:\n  means: {{ columns: [r, g, b] }}\n",
            fixture("tiny_clip_mean.onnx")
        );
        let mut schema = pixel_schema();
        let mut fields: Vec<Field> = schema.fields().iter().map(|f| f.as_ref().clone()).collect();
        fields.push(Field::new("clip_id", DataType::Utf8, false));
        schema = Schema::new(fields);
        let stage = build(&yaml, schema.clone()).unwrap();
        let px = pixel_batch(0, 5, None);
        let ids = StringArray::from(vec!["a", "a", "a", "b", "b"]);
        let b = RecordBatch::try_new(Arc::new(schema), vec![px.column(0).clone(), px.column(1).clone(), Arc::new(ids)])
            .unwrap();
        let out = Harness::new(stage.as_ref()).drive(&DriveCtx::new(0, "d", "/x"), &[(0, b)]);
        assert!(out.issues.is_empty(), "{:?}", out.issues);
        let mut got = Vec::new();
        for (_, b) in &out.batches {
            for c in ["r", "g", "b"] {
                got.push(
                    b.column_by_name(c).unwrap().as_primitive::<arrow::datatypes::Float32Type>().values().to_vec(),
                );
            }
        }
        // Clip a (frames 0..3) then clip b (3..5); frame i's channel k is i * 10 + k.
        assert_eq!(
            got,
            [
                vec![0., 10., 20.],
                vec![1., 11., 21.],
                vec![2., 12., 22.],
                vec![30., 40.],
                vec![31., 41.],
                vec![32., 42.]
            ]
        );
    }

    #[test]
    fn a_run_that_fails_gives_null_outputs_and_one_quarantine_row_per_drive() {
        if !have_runtime() {
            return;
        }
        let yaml = format!(
            "id: s\ntype: infer\nmodel: {}\nbatch: 1\nfeed: {{ name: latents, from: latent, layout: BTC }}\noutputs:\n  sums: {{ columns: [count, total] }}\n",
            fixture("tiny_fixed_t.onnx")
        );
        let clips = [("a", 4), ("b", 3), ("c", 2), ("d", 4)];
        let all = latent_batch(&clips);
        let stage = build(&yaml, all.schema().as_ref().clone()).unwrap();
        let out = Harness::new(stage.as_ref()).drive(&DriveCtx::new(0, "d", "/x"), &[(0, all)]);
        assert_eq!(out.issues.len(), 1, "{:?}", out.issues);
        let msg = &out.issues[0].message;
        assert!(msg.starts_with("5 frames got null outputs from model `tiny_fixed_t`"), "{msg}");
        let mut nulls = Vec::new();
        for (_, b) in &out.batches {
            let c = b.column_by_name("count").unwrap();
            nulls.extend((0..b.num_rows()).map(|i| c.is_null(i)));
        }
        // Clips a and d (4 frames) ran; b and c were kept, with null outputs.
        assert_eq!(nulls, [false, false, false, false, true, true, true, true, true, false, false, false, false]);
    }

    #[test]
    fn a_contract_the_model_does_not_take_lists_what_it_has() {
        if !have_runtime() {
            return;
        }
        let yaml = |feed: &str, outputs: &str| {
            format!("id: m\ntype: infer\nmodel: {}\nfeed: {feed}\noutputs:\n  {outputs}\n", fixture("tiny_mean.onnx"))
        };
        let has = "has inputs `image` f32 [?, 3, ?, ?]; outputs `mean` f32 [?, 3]";
        let cases = [
            (yaml("{ name: img, from: pixels, layout: NCHW }", "mean: { column: m }"), "no input `img`"),
            (yaml("{ name: image, from: px, layout: NCHW }", "mean: { column: m }"), "no column `px`"),
            (
                yaml("{ name: image, from: pixels, layout: BTC }", "mean: { column: m }"),
                "is not a fixed-size list of float32",
            ),
            (yaml("{ name: image, from: pixels, layout: NCHW }", "avg: { column: m }"), "no output `avg`"),
            (
                yaml("{ name: image, from: pixels, layout: NCHW }", "mean: { columns: [r, g] }"),
                "gives 3 values per frame; `columns` names 2",
            ),
            (
                yaml("{ name: image, from: pixels, layout: NCHW }", "mean: { column: n }"),
                "column `n` is in the input already",
            ),
        ];
        for (text, want) in cases {
            let problems = build(&text, pixel_schema()).unwrap_err();
            let all = problems.join("\n");
            assert!(all.contains(want), "no `{want}` in {all}");
            if want.starts_with("no input") || want.starts_with("no output") {
                assert!(all.contains(has), "no `{has}` in {all}");
            }
        }
    }

    #[test]
    fn values_per_frame_need_fixed_trailing_dimensions() {
        let t = |shape: Vec<i64>| TensorInfo { name: "x".into(), dtype: "f32".into(), shape };
        assert_eq!(per_row(&t(vec![-1, 512]), 1), Some(512));
        assert_eq!(per_row(&t(vec![-1, -1, 5]), 2), Some(5));
        assert_eq!(per_row(&t(vec![-1, 4, 4]), 1), Some(16));
        assert_eq!(per_row(&t(vec![-1, -1]), 1), None);
        assert_eq!(per_row(&t(vec![-1]), 1), Some(1));
    }
}
