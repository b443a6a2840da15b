//! `align`: puts each frame on the CAN clock and gives it the five labels at that instant (see
//! [`crate::domain::labels`]), and reports per drive where video and CAN both exist (`coverage`).
//!
//! ```yaml
//! - id: align
//!   type: align
//!   inputs: { frames: frames, kinematics: decode.kinematics }
//!   camera_offset_s: 0.0        # camera clock minus CAN clock, for every drive
//!   offset_file: synth.json     # per-drive JSON with `camera_offset_ns` (default: drives.metadata)
//!   gap_periods: 5              # a label is null where its samples are further apart than this many of its mean periods
//!   max_gap_s: 0.5              # or one threshold for every label
//!   can_gap_s: 1.0              # no kinematics row for longer than this ends a usable block
//!   rel_speed_class_kmh: 2.0    # |relative speed| below this is `steady`
//!   offset: auto                # estimate each drive's offset from the data (see below)
//!   search_s: 10                # ... within +-10 s of camera_offset_s
//!   min_confidence: 0.2         # ... used only above this confidence
//!   fallback: none              # ... else: none (frames unlabelled) or configured (camera_offset_s)
//! ```
//!
//! With `offset: auto`, each drive's offset is found by matching the rotation seen in its
//! frames with the CAN yaw rate (or, on a drive that never turns, its standstill-to-moving
//! transitions; see [`crate::domain::clock`]). The frames of a drive are held on disk
//! ([`crate::run::spill`]) until its end, when the offset is known, and then go out a few batches
//! at a time. A drive's offset file still wins where it gives `camera_offset_ns`. A drive whose
//! estimate is not confident gets an `offset_not_found` quarantine row and the fallback, never a
//! guess. A third output, `alignment`, has a row per drive: the estimate, its confidence, the
//! signals matched, the seconds of motion, and what was applied.
//!
//! The kinematics of a drive are buffered (they are small) and every frame streams through:
//! `can_time = time - camera_offset`. Outputs: `frames` (the input's columns and the label
//! columns of [`crate::domain::labels::label_fields`]) and `coverage` (one row per drive).

use crate::domain::schema::TableKind;
use std::collections::{BTreeMap, HashMap};

#[cfg(test)]
use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, Float64Array, Int64Array, RecordBatch, StringArray, TimestampNanosecondArray,
    UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, SchemaRef, TimestampNanosecondType};
use serde::Deserialize;

use super::StageKind;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::domain::labels::{self, DriveLabels, FrameLabels};
pub use crate::domain::schema::coverage_schema;
use crate::stage::{
    Counter, DriveCtx, InputMode, InputSlot, Instance, Issue, Operator, Out, Port, Progress, Reason, Report, Stage,
    StageCounts, Variant, WorkerCtx,
};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "align",
    inputs: &[
        InputSlot { name: "frames", tables: None, mode: InputMode::Streamed },
        InputSlot { name: "kinematics", tables: Some(&[TableKind::Kinematics]), mode: InputMode::Buffered },
    ],
    parse,
    keys: super::keys_of::<AlignSpec>,
    counters: &[&COVERAGE_MS, &COVERAGE_SEEN, &BLOCKS, &OFFSETS_ESTIMATED],
};

/// Milliseconds of video, CAN and both: parts `[what]` over the run and `[what, drive]`.
pub static COVERAGE_MS: Counter =
    Counter { name: "coverage_ms", about: "milliseconds of video, of CAN and of both, per drive and in all" };
/// Drives whose coverage was computed (part `[drive]`), so that one with none at all is listed.
pub static COVERAGE_SEEN: Counter = Counter { name: "coverage_seen", about: "drives whose coverage was computed" };
/// Usable blocks (spans with both video and CAN).
pub static BLOCKS: Counter = Counter { name: "blocks", about: "usable blocks (video and CAN without a gap)" };
/// Drives whose camera offset was estimated from their data (`offset: auto`).
pub static OFFSETS_ESTIMATED: Counter =
    Counter { name: "offsets_estimated", about: "drives whose camera offset was estimated from their data" };

/// What a coverage row's drive had labelled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Labelled {
    /// Video frames (`align`).
    Frames,
    /// Instants of a regular grid (`label_grid`).
    GridInstants,
}

impl Labelled {
    /// Its name in messages.
    pub fn name(self) -> &'static str {
        match self {
            Labelled::Frames => "frames",
            Labelled::GridInstants => "grid instant",
        }
    }
}

/// Drives listed one by one in the summary's coverage lines.
const COVERAGE_DRIVES_LISTED: usize = 20;

/// The run summary's coverage, of `align` and `label_grid`: the hours of video, of CAN and of
/// both, each drive's seconds (the first 20), and the `coverage` field.
pub fn coverage_report(c: &StageCounts<'_>, r: &mut Report) {
    let mut per_drive: BTreeMap<&str, BTreeMap<&str, f64>> = BTreeMap::new();
    for (drive, _) in c.by(&COVERAGE_SEEN) {
        per_drive.insert(drive, ["video", "can", "both"].into_iter().map(|k| (k, 0.0)).collect());
    }
    for (part, ms) in c.parts(&COVERAGE_MS) {
        if let [what, drive] = part {
            *per_drive.entry(drive).or_default().entry(what.as_str()).or_default() += ms as f64 / 1000.0;
        }
    }
    let json: serde_json::Map<String, serde_json::Value> = per_drive
        .iter()
        .map(|(d, cov)| {
            let cov: serde_json::Map<String, serde_json::Value> =
                cov.iter().map(|(k, v)| (format!("{k}_s"), (*v).into())).collect();
            (d.to_string(), cov.into())
        })
        .collect();
    r.field("coverage", json);
    if per_drive.is_empty() {
        return;
    }
    let h = |k: &str| c.by(&COVERAGE_MS).filter(|(w, _)| *w == k).map(|(_, ms)| ms).sum::<i64>() as f64 / 3.6e6;
    r.line(format!(
        "coverage:    {:.2} h of video, {:.2} h of CAN, {:.2} h of both in {} blocks",
        h("video"),
        h("can"),
        h("both"),
        c.get(&BLOCKS)
    ));
    for (drive, cov) in per_drive.iter().take(COVERAGE_DRIVES_LISTED) {
        let g = |k: &str| cov.get(k).copied().unwrap_or(0.0);
        r.line(format!("  drive {drive}: video {:.1} s, CAN {:.1} s, both {:.1} s", g("video"), g("can"), g("both")));
    }
    if per_drive.len() > COVERAGE_DRIVES_LISTED {
        r.line(format!("  ... {} more drives in the coverage table", per_drive.len() - COVERAGE_DRIVES_LISTED));
    }
}

/// Label options shared with `label_grid`.
#[derive(Debug, Clone)]
pub struct LabelSpec {
    /// A label is null where its samples are further apart than this many median periods.
    pub gap_periods: f64,
    /// One gap threshold for every label, seconds (instead of `gap_periods`).
    pub max_gap_s: Option<f64>,
    /// Lead relative speeds within this many km/h of zero are `steady`.
    pub rel_speed_class_kmh: f64,
    /// No kinematics row for longer than this (seconds) ends a usable block.
    pub can_gap_s: f64,
}

/// Default of `gap_periods`.
pub fn default_gap_periods() -> f64 {
    labels::DEFAULT_GAP_PERIODS
}
/// Default of `can_gap_s`.
pub fn default_can_gap_s() -> f64 {
    labels::DEFAULT_CAN_GAP_NS as f64 / 1e9
}
/// Default of `rel_speed_class_kmh`.
pub fn default_class_kmh() -> f64 {
    2.0
}

impl LabelSpec {
    /// Checks the values; records problems.
    pub fn check(&self, node: &Node, ctx: &mut Ctx<'_>) -> bool {
        let mut ok = true;
        if !super::positive(self.gap_periods) {
            ctx.problems.at(super::pos_of(node, "gap_periods"), "`gap_periods` must be positive");
            ok = false;
        }
        if self.max_gap_s.is_some_and(|g| !super::positive(g)) {
            ctx.problems.at(super::pos_of(node, "max_gap_s"), "`max_gap_s` must be positive");
            ok = false;
        }
        if !super::positive(self.can_gap_s) {
            ctx.problems.at(super::pos_of(node, "can_gap_s"), "`can_gap_s` must be positive");
            ok = false;
        }
        if !(super::positive(self.rel_speed_class_kmh) || self.rel_speed_class_kmh == 0.0) {
            ctx.problems.at(super::pos_of(node, "rel_speed_class_kmh"), "`rel_speed_class_kmh` must be at least 0");
            ok = false;
        }
        ok
    }

    /// The drive's labels from its kinematics batches.
    pub fn drive_labels(&self, batches: &[RecordBatch]) -> DriveLabels {
        DriveLabels::from_kinematics(
            batches,
            self.max_gap_s.map(|s| (s * 1e9) as i64),
            self.gap_periods,
            (self.can_gap_s * 1e9) as i64,
        )
    }
}

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct AlignSpec {
    /// Camera clock minus CAN clock, seconds, for every drive (a drive's own `camera_offset_ns` in its offset file wins).
    #[serde(default)]
    camera_offset_s: f64,
    /// Per-drive JSON file with `camera_offset_ns` (default: `drives.metadata`).
    #[serde(default)]
    offset_file: Option<String>,
    /// Frame rate of the input frames (default: what the frames' schema says).
    #[serde(default)]
    fps: Option<f64>,
    /// A label is null where its samples are further apart than this many of its mean periods.
    #[serde(default = "default_gap_periods")]
    gap_periods: f64,
    /// Or one threshold for every label, seconds (instead of `gap_periods`).
    #[serde(default)]
    max_gap_s: Option<f64>,
    /// A relative speed of magnitude below this is `steady` in `lead_rel_speed_class`, km/h.
    #[serde(default = "default_class_kmh")]
    rel_speed_class_kmh: f64,
    /// No kinematics row for longer than this ends a usable block, seconds.
    #[serde(default = "default_can_gap_s")]
    can_gap_s: f64,
    /// `auto`: estimate each drive's camera offset from its frames and CAN.
    #[serde(default)]
    offset: Option<OffsetMode>,
    /// With `offset: auto`: the search range around `camera_offset_s`, seconds.
    #[serde(default = "default_search_s")]
    search_s: f64,
    /// With `offset: auto`: an estimate is applied only above this confidence.
    #[serde(default = "default_min_confidence")]
    min_confidence: f64,
    /// With `offset: auto`, for a drive whose estimate is not confident: `none` (its frames stay unlabelled) or `configured` (`camera_offset_s`).
    #[serde(default)]
    fallback: Fallback,
}

/// `offset:`: how each drive's offset is found beyond the configured one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
enum OffsetMode {
    /// Estimated from the data.
    Auto,
}

/// What a drive whose offset could not be estimated gets.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Fallback {
    /// No offset: its frames are left unlabelled.
    #[default]
    None,
    /// The configured `camera_offset_s`.
    Configured,
}

fn default_search_s() -> f64 {
    10.0
}
fn default_min_confidence() -> f64 {
    crate::domain::clock::Search::default().min_confidence
}

/// The frame rate a frames schema declares (`dashflow.fps`), or the stage's `fps:`.
pub fn frame_rate(node: &Node, ctx: &mut Ctx<'_>, input: &Port, fps: Option<f64>) -> Option<f64> {
    let declared = input.schema.metadata().get("dashflow.fps").and_then(|v| v.parse::<f64>().ok());
    match fps.or(declared) {
        Some(f) if f > 0.0 && f.is_finite() => Some(f),
        Some(f) => {
            ctx.problems.at(super::pos_of(node, "fps"), format!("`fps` must be positive, not {f}"));
            None
        }
        None => {
            ctx.problems.at(node.pos, format!("input `{}` does not say its frame rate: give `fps:`", input.name));
            None
        }
    }
}

fn parse(node: &Node, ctx: &mut Ctx<'_>, inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: AlignSpec = stage_config(node, ctx.problems)?;
    let label_spec = LabelSpec {
        gap_periods: spec.gap_periods,
        max_gap_s: spec.max_gap_s,
        rel_speed_class_kmh: spec.rel_speed_class_kmh,
        can_gap_s: spec.can_gap_s,
    };
    let ok = label_spec.check(node, ctx);
    let frames = inputs.first()?;
    let fps = frame_rate(node, ctx, frames, spec.fps)?;
    match frames.schema.field_with_name("time").map(|f| f.data_type().clone()) {
        Ok(DataType::Timestamp(arrow::datatypes::TimeUnit::Nanosecond, _)) => {}
        _ => {
            ctx.problems.at(node.pos, format!("input `{}` has no `time` column (timestamp[ns]) to align", frames.name));
            return None;
        }
    }
    for f in labels::label_fields().iter().map(|f| f.name().clone()).chain(["can_time".to_string()]) {
        if frames.schema.field_with_name(&f).is_ok() {
            ctx.problems.at(node.pos, format!("input `{}` already has a column `{f}`", frames.name));
            return None;
        }
    }
    let auto = spec.offset == Some(OffsetMode::Auto);
    let pixels = frames.schema.field_with_name("pixels").ok().and_then(|f| {
        let v: Vec<usize> = serde_json::from_str(f.metadata().get("dashflow.shape")?).ok()?;
        matches!(v[..], [_, _, 3]).then(|| (v[1], v[0]))
    });
    let mut ok = ok;
    if auto && pixels.is_none() {
        ctx.problems.at(
            super::pos_of(node, "offset"),
            format!(
                "`offset: auto` reads the frames' pixels: input `{}` has no `pixels` tensor (`encoding: tensor`)",
                frames.name
            ),
        );
        ok = false;
    }
    if !super::positive(spec.search_s) || !(spec.min_confidence.is_finite()) {
        ctx.problems.at(node.pos, "`search_s` must be positive and `min_confidence` a number");
        ok = false;
    }
    if !ok {
        return None;
    }
    let labelled = crate::domain::schema::labelled_frames_schema(&frames.schema);
    let mut meta = labelled.metadata().clone();
    meta.insert("dashflow.fps".to_string(), fps.to_string());
    let schema = Arc::new(labelled.with_metadata(meta));
    let offset_file = spec.offset_file.clone().unwrap_or_else(|| ctx.drives.metadata.clone());
    let offset_ns = (spec.camera_offset_s * 1e9).round() as i64;
    let auto = auto.then(|| Auto {
        search: crate::domain::clock::Search {
            range_ns: (spec.search_s * 1e9) as i64,
            center_ns: offset_ns,
            min_confidence: spec.min_confidence,
            ..Default::default()
        },
        fallback: spec.fallback,
        spill_root: ctx.output.to_path_buf(),
        size: pixels.expect("checked"),
    });
    Some(Arc::new(Align {
        ports: [
            Port::new("frames", TableKind::LabelledFrames, schema),
            Port::new("coverage", TableKind::Coverage, coverage_schema()),
            Port::new("alignment", TableKind::Alignment, crate::domain::schema::alignment_schema()),
        ],
        offset_ns,
        offset_file,
        period_ns: (1e9 / fps).round() as i64,
        labels: label_spec,
        auto,
        estimate_only: false,
    }))
}

/// `offset: auto` settings.
#[derive(Debug, Clone)]
pub struct Auto {
    search: crate::domain::clock::Search,
    fallback: Fallback,
    /// Where drives' frames wait for their offset (the pipeline's output).
    spill_root: std::path::PathBuf,
    /// (width, height) of the frames.
    size: (usize, usize),
}

/// The validated stage.
#[derive(Debug, Clone)]
pub struct Align {
    ports: [Port; 3],
    offset_ns: i64,
    offset_file: String,
    period_ns: i64,
    labels: LabelSpec,
    auto: Option<Auto>,
    /// Only estimate offsets (`dashflow align`): no frames out, nothing held.
    estimate_only: bool,
}

impl Align {
    /// The same stage that only estimates and reports each drive's offset (its `alignment`
    /// rows), for `dashflow align`; `None` without `offset: auto`.
    pub fn estimating(&self) -> Option<Align> {
        self.auto.as_ref().map(|_| Align { estimate_only: true, ..self.clone() })
    }
}

impl Stage for Align {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn report(&self, c: &StageCounts<'_>) -> Report {
        let mut r = Report::default();
        coverage_report(c, &mut r);
        let estimated = c.get(&OFFSETS_ESTIMATED);
        if estimated > 0 {
            r.field(OFFSETS_ESTIMATED.name, estimated);
            r.line(format!("offsets:     {estimated} drives' camera offsets estimated from their data"));
        }
        r
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(AlignOp { cfg: self.clone(), drives: HashMap::new() }))
    }

    fn variant(&self, variant: Variant) -> Option<Arc<dyn Stage>> {
        match variant {
            Variant::EstimateOffsets => self.estimating().map(|a| Arc::new(a) as Arc<dyn Stage>),
        }
    }
}

/// Where a drive's camera offset came from (`applied_from` in the alignment and coverage
/// tables).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum OffsetSource {
    /// The pipeline's `camera_offset_s` (also the fallback of `offset: auto`).
    Pipeline,
    /// The drive's offset file, by name.
    File(String),
    /// Estimated from the frames and the CAN data (`offset: auto`).
    Estimate,
}

impl OffsetSource {
    /// Its name in the tables: `pipeline`, `estimate`, or the offset file's name.
    pub fn name(&self) -> &str {
        match self {
            OffsetSource::Pipeline => "pipeline",
            OffsetSource::File(f) => f,
            OffsetSource::Estimate => "estimate",
        }
    }
}

/// A drive's camera offset: from its offset file when that has `camera_offset_ns`, else the
/// pipeline's. `Err` when the file exists but cannot be used.
pub fn drive_offset(drive: &DriveCtx, file: &str, default_ns: i64) -> Result<(i64, OffsetSource), String> {
    let path = drive.dir.join(file);
    if !drive.dir.is_dir() || !path.is_file() {
        return Ok((default_ns, OffsetSource::Pipeline));
    }
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("{}: not JSON: {e}", path.display()))?;
    match v.get("camera_offset_ns") {
        None => Ok((default_ns, OffsetSource::Pipeline)),
        Some(n) => match n.as_i64() {
            Some(n) => Ok((n, OffsetSource::File(file.to_string()))),
            None => Err(format!("{}: `camera_offset_ns` is {n}, not an integer of nanoseconds", path.display())),
        },
    }
}

/// What a drive's coverage row is computed from: each frame's CAN time, whether CAN covers it
/// and whether it has every label, in arrival order.
#[derive(Debug, Default)]
pub struct CoverageAcc {
    frames: Vec<(Option<i64>, bool, bool)>,
}

impl CoverageAcc {
    /// One frame.
    pub fn push(&mut self, can_time: Option<i64>, can_covered: bool, labelled: bool) {
        self.frames.push((can_time, can_covered, labelled));
    }

    /// Blocks: runs of frames covered by CAN, each no more than 1.5 periods after the previous,
    /// in arrival order (what `clip` cuts windows from). Returns (frames, start, end) per block.
    pub fn blocks(&self, period_ns: i64) -> Vec<(u64, i64, i64)> {
        let mut out: Vec<(u64, i64, i64)> = Vec::new();
        let mut prev: Option<i64> = None;
        for &(t, covered, _) in &self.frames {
            match (t, covered) {
                (Some(t), true) => {
                    match (prev, out.last_mut()) {
                        (Some(p), Some(b)) if continues(p, t, period_ns) => {
                            b.0 += 1;
                            b.2 = t;
                        }
                        _ => out.push((1, t, t)),
                    }
                    prev = Some(t);
                }
                _ => prev = None,
            }
        }
        out
    }

    /// The coverage row of the drive; `video: false` for instants of a grid (`label_grid`),
    /// which are no video.
    pub fn row(
        &self,
        offset: Option<(i64, OffsetSource)>,
        drive: &DriveLabels,
        period_ns: i64,
        video: bool,
    ) -> Coverage {
        let video_spans = if video {
            let times = self.frames.iter().filter_map(|f| f.0);
            labels::merge(times.map(|t| (t, t + period_ns)).collect(), period_ns / 2)
        } else {
            Vec::new()
        };
        let can_spans = drive.covered();
        let blocks = self.blocks(period_ns);
        let both_ns: i64 = blocks.iter().map(|b| b.0 as i64 * period_ns).sum();
        let longest = blocks.iter().map(|b| b.0 as i64 * period_ns).max().unwrap_or(0);
        Coverage {
            offset,
            frames: if video { self.frames.len() as u64 } else { 0 },
            labelled: self.frames.iter().filter(|f| f.2).count() as u64,
            video: (video_spans.first().map(|s| s.0), video_spans.last().map(|s| s.1)),
            can: (drive.rows.t.first().copied(), drive.rows.t.last().copied()),
            video_s: labels::total(&video_spans) as f64 / 1e9,
            can_s: labels::total(&can_spans) as f64 / 1e9,
            both_s: both_ns as f64 / 1e9,
            blocks: blocks.len() as u32,
            longest_s: longest as f64 / 1e9,
        }
    }
}

/// Whether a frame at `t` continues a block whose last frame was at `prev`.
pub fn continues(prev: i64, t: i64, period_ns: i64) -> bool {
    let d = t - prev;
    d > period_ns / 2 && d <= period_ns * 3 / 2
}

/// A drive's coverage.
#[derive(Debug, Clone, PartialEq)]
pub struct Coverage {
    /// The camera offset applied and where it came from (`None`: no usable offset).
    pub offset: Option<(i64, OffsetSource)>,
    /// Frames seen.
    pub frames: u64,
    /// Frames with every label.
    pub labelled: u64,
    /// First and last instant of video, CAN clock.
    pub video: (Option<i64>, Option<i64>),
    /// First and last CAN sample.
    pub can: (Option<i64>, Option<i64>),
    /// Seconds of video, of CAN (no dropout longer than the CAN gap), of both (frames in blocks).
    pub video_s: f64,
    /// See `video_s`.
    pub can_s: f64,
    /// See `video_s`.
    pub both_s: f64,
    /// Blocks.
    pub blocks: u32,
    /// The longest block, s.
    pub longest_s: f64,
}

impl Coverage {
    /// The row as a batch of [`coverage_schema`].
    pub fn batch(&self) -> RecordBatch {
        let ts = |v: Option<i64>| Arc::new(TimestampNanosecondArray::from(vec![v]).with_timezone("UTC")) as ArrayRef;
        let f = |v: f64| Arc::new(Float64Array::from(vec![v])) as ArrayRef;
        let cols: Vec<ArrayRef> = vec![
            Arc::new(Int64Array::from(vec![self.offset.as_ref().map(|o| o.0)])),
            Arc::new(StringArray::from(vec![self.offset.as_ref().map_or("none", |o| o.1.name())])),
            Arc::new(UInt64Array::from(vec![self.frames])),
            Arc::new(UInt64Array::from(vec![self.labelled])),
            ts(self.video.0),
            ts(self.video.1),
            ts(self.can.0),
            ts(self.can.1),
            f(self.video_s),
            f(self.can_s),
            f(self.both_s),
            Arc::new(UInt32Array::from(vec![self.blocks])),
            f(self.longest_s),
        ];
        RecordBatch::try_new(coverage_schema(), cols).expect("coverage schema")
    }

    /// Emits the row on `port`, the run summary's coverage statistics, and a `no_overlap`
    /// issue when no frame (or grid instant) could be labelled.
    pub fn emit(&self, drive: &DriveCtx, port: usize, unit: Labelled, out: &mut Out) {
        let what = unit.name();
        out.batch(port, self.batch());
        let ms = |s: f64| (s * 1000.0).round() as i64;
        for (k, v) in [("video", self.video_s), ("can", self.can_s), ("both", self.both_s)] {
            out.count_in(&COVERAGE_MS, &[k], ms(v));
            out.count_in(&COVERAGE_MS, &[k, &drive.id], ms(v));
        }
        out.count(&BLOCKS, self.blocks as i64);
        // Counts the drive in the summary's coverage even where all its figures are zero.
        out.count_in(&COVERAGE_SEEN, &[&drive.id], 1);
        if self.both_s == 0.0 {
            let side = match (self.frames, self.can_s > 0.0) {
                (0, _) if unit == Labelled::Frames => "the drive has no video frames".to_string(),
                (_, false) => "the drive has no usable CAN kinematics".to_string(),
                _ => format!(
                    "video ({:.1} s) and CAN ({:.1} s) do not overlap on the CAN clock with camera offset {}",
                    self.video_s,
                    self.can_s,
                    self.offset.as_ref().map_or("none".into(), |o| format!("{:.3} s", o.0 as f64 / 1e9))
                ),
            };
            out.issue(Issue::new(drive, Reason::NoOverlap, format!("no {what} is covered by CAN: {side}")));
        }
    }
}

/// A drive being aligned.
#[derive(Default)]
struct DriveState {
    kinematics: Vec<RecordBatch>,
    labels: Option<DriveLabels>,
    /// The offset applied, once decided (`Some(None)`: none).
    offset: Option<Option<(i64, OffsetSource)>>,
    /// With `offset: auto`: the frames' motion and the frames held until the drive's end.
    waiting: Option<Waiting>,
    /// The frames held, being given back at the drive's end.
    reading: Option<crate::run::spill::SpillReader>,
    coverage: CoverageAcc,
    /// The last frame's CAN time and file, to find overlapping files.
    last: Option<(i64, String)>,
    /// Its alignment row is out (an offset estimated early emits it when decided).
    alignment_out: bool,
    overlaps: Vec<(String, String)>,
}

/// A drive waiting for its estimated offset.
struct Waiting {
    motion: crate::domain::clock::Motion,
    spill: Option<crate::run::spill::Spill>,
    failed: bool,
    /// The drive's CAN yaw rate and speed for the search, made at the first try.
    grids: Option<(crate::domain::clock::Grid, crate::domain::clock::Grid)>,
    /// Pairs at the last early try.
    tried_at: usize,
}

/// Pairs of frames before the first early try of the offset (30 s at 5 fps).
const EARLY_EVERY: usize = 150;

/// An early estimate (before the drive's end) is taken only when this sure: the frames held
/// so far then go out, and the rest of the drive streams through without being held.
fn sure_early(e: &crate::domain::clock::Estimate, s: &crate::domain::clock::Search) -> bool {
    e.confident(s) && e.confidence >= 2.0 * s.min_confidence && e.peak >= 0.9
}

struct AlignOp {
    /// The stage's settings.
    cfg: Align,
    drives: HashMap<u64, DriveState>,
}

impl AlignOp {
    fn prepare(&mut self, drive: &DriveCtx, out: &mut Out) -> &mut DriveState {
        let d = self.drives.entry(drive.seq).or_default();
        if d.labels.is_none() {
            d.labels = Some(self.cfg.labels.drive_labels(&std::mem::take(&mut d.kinematics)));
        }
        if d.offset.is_none() && d.waiting.is_none() {
            match drive_offset(drive, &self.cfg.offset_file, self.cfg.offset_ns) {
                // Estimated unless the drive's own file gives a number.
                Ok((_, from)) if self.cfg.auto.is_some() && from == OffsetSource::Pipeline => {
                    d.waiting = Some(Waiting {
                        motion: Default::default(),
                        spill: None,
                        failed: false,
                        grids: None,
                        tried_at: 0,
                    })
                }
                Ok(o) => d.offset = Some(Some(o)),
                Err(e) => {
                    out.issue(
                        Issue::new(drive, Reason::BadMetadata, format!("{e}; the drive's frames are left unlabelled"))
                            .file(&drive.dir.join(&self.cfg.offset_file)),
                    );
                    d.offset = Some(None);
                }
            }
        }
        d
    }

    /// A drive's frames while its offset is being estimated: their motion noted, the frames
    /// held on disk.
    fn hold(&mut self, drive: &DriveCtx, batch: &RecordBatch, out: &mut Out) {
        let auto = self.cfg.auto.clone().expect("waiting only with offset: auto");
        let (estimate_only, max_dt) = (self.cfg.estimate_only, self.cfg.period_ns * 3 / 2);
        let w = self.drives.get_mut(&drive.seq).and_then(|d| d.waiting.as_mut()).expect("waiting");
        let time = batch.column_by_name("time").expect("checked").as_primitive::<TimestampNanosecondType>();
        let px = batch.column_by_name("pixels").expect("checked").as_fixed_size_binary();
        for i in 0..batch.num_rows() {
            let t = time.is_valid(i).then(|| time.value(i));
            w.motion.push(px.value(i), auto.size.0, auto.size.1, t, max_dt);
        }
        if estimate_only || w.failed {
            return;
        }
        let result = match &mut w.spill {
            Some(s) => s.write(batch),
            None => crate::run::spill::Spill::create(&auto.spill_root, &drive.id, &batch.schema()).and_then(|mut s| {
                let r = s.write(batch);
                w.spill = Some(s);
                r
            }),
        };
        if let Err(e) = result {
            w.failed = true;
            if let Some(s) = w.spill.take() {
                s.abort();
            }
            out.issue(Issue::new(
                drive,
                Reason::WriteFailed,
                format!("cannot hold the frames until the offset is known: {e}"),
            ));
        }
    }

    /// Decides a waiting drive's offset: at its end (`last`), the estimate or the fallback;
    /// before (after `EARLY_EVERY` pairs, then each time they double), only an estimate that
    /// is `sure_early`. Returns
    /// whether it decided.
    fn decide(&mut self, drive: &DriveCtx, out: &mut Out, last: bool) -> bool {
        let auto = self.cfg.auto.clone().expect("waiting only with offset: auto");
        let configured = self.cfg.offset_ns;
        let Some(d) = self.drives.get_mut(&drive.seq) else { return false };
        let labels = d.labels.as_ref().expect("prepared");
        let Some(w) = d.waiting.as_mut() else { return false };
        // Tried after 30 s of frames, then each time they have doubled: a long drive with nothing
        // to match costs a few searches, not one every 30 s.
        if !last && (w.failed || w.motion.pairs.len() < (2 * w.tried_at).max(EARLY_EVERY)) {
            return false;
        }
        w.tried_at = w.motion.pairs.len();
        let (yaw, speed) = w.grids.get_or_insert_with(|| can_grids(labels));
        let e = crate::domain::clock::estimate(&w.motion.pairs, yaw, speed, &auto.search);
        if !last && !sure_early(&e, &auto.search) {
            return false;
        }
        let w = d.waiting.take().expect("waiting");
        tracing::debug!(
            drive = %drive.id,
            pairs = w.motion.pairs.len(),
            held_rows = w.spill.as_ref().map_or(0, |s| s.rows()),
            at_end = last,
            confidence = e.confidence,
            "camera offset decided"
        );
        let applied = if e.confident(&auto.search) {
            Some((e.offset_ns.expect("confident"), OffsetSource::Estimate))
        } else {
            let what = match e.offset_ns {
                None => format!(
                    "nothing to match: {:.0} s of motion on CAN, no turn or stop the frames could be matched with",
                    e.motion_s
                ),
                Some(o) => format!(
                    "the best match ({:.3} s) has confidence {:.2}, below {:.2}",
                    o as f64 / 1e9,
                    e.confidence,
                    auto.search.min_confidence
                ),
            };
            let fallback = match auto.fallback {
                Fallback::None => "its frames are left unlabelled".to_string(),
                Fallback::Configured => format!("the configured offset {:.3} s is applied", configured as f64 / 1e9),
            };
            out.issue(Issue::new(
                drive,
                Reason::OffsetNotFound,
                format!("camera offset not estimated ({what}); {fallback}"),
            ));
            (auto.fallback == Fallback::Configured).then_some((configured, OffsetSource::Pipeline))
        };
        out.count(&OFFSETS_ESTIMATED, i64::from(applied.as_ref().is_some_and(|a| a.1 == OffsetSource::Estimate)));
        out.batch(2, alignment_row(Some(&e), configured, applied.as_ref()));
        d.offset = Some(applied);
        d.alignment_out = true;
        if let Some(spill) = w.spill {
            match spill.finish() {
                Ok(r) => d.reading = Some(r),
                Err(e) => {
                    out.issue(Issue::new(drive, Reason::WriteFailed, format!("cannot read the held frames back: {e}")))
                }
            }
        }
        true
    }

    /// Gives back every held frame of a drive decided early (at most the frames of the first
    /// tries: a minute or two of the drive), labelled.
    fn release(&mut self, drive: &DriveCtx, out: &mut Out) {
        let (schema, class) = (self.cfg.ports[0].schema.clone(), self.cfg.labels.rel_speed_class_kmh);
        let Some(d) = self.drives.get_mut(&drive.seq) else { return };
        let Some(mut reader) = d.reading.take() else { return };
        while let Some(b) = reader.next_batch() {
            match b.and_then(|b| label_batch(&schema, class, d, &b).map_err(|e| e.to_string())) {
                Ok(l) => out.batch(0, l),
                Err(e) => {
                    out.issue(Issue::new(
                        drive,
                        Reason::StageFailed,
                        format!("the held frames cannot be read back: {e}"),
                    ));
                    break;
                }
            }
        }
    }

    /// The drive's coverage row and overlap issues, once all its frames are out.
    fn finish(&mut self, drive: &DriveCtx, out: &mut Out) {
        let Some(d) = self.drives.remove(&drive.seq) else { return };
        for (a, b) in &d.overlaps {
            out.issue(Issue::new(
                drive,
                Reason::VideoOverlap,
                format!("video files {a} and {b} cover the same time: a block ends where they overlap"),
            ));
        }
        let labels = d.labels.unwrap_or_default();
        let row = d.coverage.row(d.offset.flatten(), &labels, self.cfg.period_ns, true);
        row.emit(drive, 1, Labelled::Frames, out);
    }
}

/// The CAN yaw rate and speed of a drive on a 10 ms grid, for the offset search.
fn can_grids(labels: &DriveLabels) -> (crate::domain::clock::Grid, crate::domain::clock::Grid) {
    let (a, z) = (labels.rows.t.first().copied().unwrap_or(0), labels.rows.t.last().copied().unwrap_or(0));
    let grid = |k: usize| crate::domain::clock::Grid::sample(a, z, 10_000_000, |t| labels.series[k].linear(t).value);
    (grid(1), grid(0))
}

/// One row of the alignment table.
fn alignment_row(
    e: Option<&crate::domain::clock::Estimate>,
    configured: i64,
    applied: Option<&(i64, OffsetSource)>,
) -> RecordBatch {
    let f = |v: f64| Arc::new(Float64Array::from(vec![v])) as ArrayRef;
    let cols: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from(vec![e.and_then(|e| e.offset_ns)])),
        f(e.map_or(0.0, |e| e.confidence)),
        f(e.map_or(0.0, |e| e.peak)),
        Arc::new(StringArray::from(vec![e.map_or(String::new(), |e| e.signals.join(","))])),
        f(e.map_or(0.0, |e| e.motion_s)),
        Arc::new(Float64Array::from(vec![None::<f64>])),
        Arc::new(Int64Array::from(vec![configured])),
        Arc::new(Int64Array::from(vec![applied.map(|a| a.0)])),
        Arc::new(StringArray::from(vec![applied.map_or("none", |a| a.1.name())])),
    ];
    RecordBatch::try_new(crate::domain::schema::alignment_schema(), cols).expect("alignment schema")
}

/// Labels a batch of frames with the drive's decided offset (noting coverage and overlaps).
fn label_batch(
    schema: &SchemaRef,
    class_kmh: f64,
    d: &mut DriveState,
    batch: &RecordBatch,
) -> Result<RecordBatch, arrow::error::ArrowError> {
    let labels = d.labels.as_ref().expect("prepared");
    let offset = d.offset.clone().flatten().map(|o| o.0);
    let time = batch.column_by_name("time").expect("checked at validation").as_primitive::<TimestampNanosecondType>();
    let files = batch.column_by_name("source_file").and_then(|c| c.as_string_opt::<i32>().cloned());
    let mut can_time = Vec::with_capacity(batch.num_rows());
    let mut rows: Vec<FrameLabels> = Vec::with_capacity(batch.num_rows());
    for i in 0..batch.num_rows() {
        let t = (time.is_valid(i)).then(|| time.value(i)).zip(offset).map(|(t, o)| t - o);
        let l = match t {
            Some(t) => labels.at(t),
            None => FrameLabels::NONE,
        };
        if let (Some(t), Some(files)) = (t, &files) {
            let file = files.value(i);
            if let Some((last, last_file)) = &d.last
                && t < *last
                && last_file != file
                && !d.overlaps.iter().any(|(a, b)| a == last_file && b == file)
            {
                d.overlaps.push((last_file.clone(), file.to_string()));
            }
            if d.last.as_ref().is_none_or(|(_, f)| f != file) {
                d.last = Some((t, file.to_string()));
            } else if let Some(l) = d.last.as_mut() {
                l.0 = t;
            }
        }
        d.coverage.push(t, l.can_covered, l.labelled);
        can_time.push(t);
        rows.push(l);
    }
    let mut cols: Vec<ArrayRef> = batch.columns().to_vec();
    cols.push(Arc::new(TimestampNanosecondArray::from(can_time).with_timezone("UTC")));
    cols.extend(labels::label_columns(&rows, class_kmh));
    RecordBatch::try_new(schema.clone(), cols)
}

impl Operator for AlignOp {
    fn on_batch(&mut self, drive: &DriveCtx, input: usize, batch: &RecordBatch, out: &mut Out) {
        if input == 1 {
            self.drives.entry(drive.seq).or_default().kinematics.push(batch.clone());
            return;
        }
        if self.prepare(drive, out).waiting.is_some() {
            self.hold(drive, batch, out);
            if !self.cfg.estimate_only && self.decide(drive, out, false) {
                self.release(drive, out);
            }
            return;
        }
        if self.cfg.estimate_only {
            return;
        }
        let (schema, class) = (self.cfg.ports[0].schema.clone(), self.cfg.labels.rel_speed_class_kmh);
        let d = self.drives.get_mut(&drive.seq).expect("prepared");
        match label_batch(&schema, class, d, batch) {
            Ok(b) => out.batch(0, b),
            Err(e) => out.issue(Issue::new(drive, Reason::StageFailed, format!("a frames batch does not fit: {e}"))),
        }
    }

    fn on_drive_end(&mut self, drive: &DriveCtx, out: &mut Out) {
        let waiting = self.prepare(drive, out).waiting.is_some();
        if waiting {
            self.decide(drive, out, true);
        } else {
            let d = self.drives.get_mut(&drive.seq).expect("prepared");
            if !d.alignment_out {
                out.batch(2, alignment_row(None, self.cfg.offset_ns, d.offset.clone().flatten().as_ref()));
                d.alignment_out = true;
            }
        }
        if self.drives.get(&drive.seq).is_some_and(|d| d.reading.is_none()) {
            if self.cfg.estimate_only {
                self.drives.remove(&drive.seq);
            } else {
                self.finish(drive, out);
            }
        }
    }

    fn drain_drive(&mut self, drive: &DriveCtx, budget: usize, out: &mut Out) -> Progress {
        let (schema, class) = (self.cfg.ports[0].schema.clone(), self.cfg.labels.rel_speed_class_kmh);
        let Some(d) = self.drives.get_mut(&drive.seq) else { return Progress::Done };
        let Some(mut reader) = d.reading.take() else { return Progress::Done };
        for _ in 0..budget.max(1) {
            match reader.next_batch() {
                Some(Ok(b)) => match label_batch(&schema, class, d, &b) {
                    Ok(l) => out.batch(0, l),
                    Err(e) => {
                        out.issue(Issue::new(drive, Reason::StageFailed, format!("a frames batch does not fit: {e}")))
                    }
                },
                Some(Err(e)) => {
                    out.issue(Issue::new(
                        drive,
                        Reason::StageFailed,
                        format!("the held frames cannot be read back: {e}"),
                    ));
                    break;
                }
                None => {
                    drop(reader);
                    self.finish(drive, out);
                    return Progress::Done;
                }
            }
        }
        d.reading = Some(reader);
        Progress::More
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::harness::Harness;
    use arrow::array::BooleanArray;
    use arrow::datatypes::Schema;

    pub(super) fn kin(t: &[i64], speed: f64) -> RecordBatch {
        let n = t.len();
        let cols: Vec<ArrayRef> = vec![
            Arc::new(TimestampNanosecondArray::from(t.to_vec()).with_timezone("UTC")),
            Arc::new(arrow::array::UInt8Array::from(vec![0u8; n])),
            Arc::new(Float64Array::from(vec![speed; n])),
            Arc::new(Float64Array::from(vec![1.0; n])),
            Arc::new(BooleanArray::from(vec![false; n])),
            Arc::new(Float64Array::from(vec![None; n])),
            Arc::new(Float64Array::from(vec![None; n])),
        ];
        RecordBatch::try_new(crate::can::kinematics::kinematics_schema(), cols).unwrap()
    }

    pub(super) fn frames_port() -> Port {
        let s = crate::domain::schema::frames_schema(2, 2);
        let meta = HashMap::from([("dashflow.fps".to_string(), "5".to_string())]);
        Port::new("frames", TableKind::VideoFrames, Arc::new(Schema::new_with_metadata(s.fields().clone(), meta)))
    }

    pub(super) fn frames(times: &[i64], file: &str) -> RecordBatch {
        let n = times.len();
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(vec![file; n])),
            Arc::new(UInt64Array::from_iter_values(0..n as u64)),
            Arc::new(Int64Array::from(vec![0; n])),
            Arc::new(Int64Array::from(vec![0; n])),
            Arc::new(TimestampNanosecondArray::from(times.to_vec()).with_timezone("UTC")),
            Arc::new(arrow::array::FixedSizeBinaryArray::try_from_iter((0..n).map(|_| vec![0u8; 12])).unwrap()),
            arrow::array::new_null_array(&DataType::Utf8, n),
            arrow::array::new_null_array(&DataType::Utf8, n),
        ];
        RecordBatch::try_new(frames_port().schema, cols).unwrap()
    }

    fn build(yaml: &str) -> Arc<dyn Stage> {
        let node = crate::config::yaml::parse(yaml).unwrap().unwrap();
        let kp = Port::new("kinematics", TableKind::Kinematics, crate::can::kinematics::kinematics_schema());
        let (stage, problems) = crate::config::with_test_ctx(serde_json::json!({"path": "."}), Path::new("."), |ctx| {
            parse(&node, ctx, &[&frames_port(), &kp])
        });
        assert!(problems.is_empty(), "{problems:?}");
        stage.unwrap()
    }

    const S: i64 = 1_000_000_000;

    #[test]
    fn frames_get_can_time_labels_and_coverage() {
        let stage = build("id: a\ntype: align\ncamera_offset_s: 1.5\n");
        let drive = DriveCtx::new(0, "d", "/nonexistent");
        // CAN samples every 100 ms from 10 s to 20 s, a gap from 14 to 16 s.
        let t: Vec<i64> = (100..=200).map(|i| i * S / 10).filter(|&t| !(14 * S < t && t < 16 * S)).collect();
        // Frames at 5 fps from camera time 11.5 s (CAN 10 s) for 12 s.
        let ft: Vec<i64> = (0..60).map(|i| 23 * S / 2 + i * S / 5).collect();
        let out = Harness::new(stage.as_ref()).drive(&drive, &[(1, kin(&t, 36.0)), (0, frames(&ft, "f.mp4"))]);
        let b = &out.batches[0].1;
        assert_eq!(out.batches[0].0, 0);
        let can = b.column_by_name("can_time").unwrap().as_primitive::<TimestampNanosecondType>();
        assert_eq!(can.value(0), 10 * S);
        let labelled = b.column_by_name("labelled").unwrap().as_boolean();
        // Labelled: 10 .. 14 s (21 frames) and 16 .. 20 s (21 frames); the last two beyond 20 s.
        assert_eq!(labelled.true_count(), 42);
        assert!(!labelled.value(22) && labelled.value(30));
        let cov = out.batches.iter().find(|b| b.0 == 1).expect("a coverage row");
        let c = &cov.1;
        assert_eq!(c.column_by_name("blocks").unwrap().as_primitive::<arrow::datatypes::UInt32Type>().value(0), 2);
        let f = |n: &str| c.column_by_name(n).unwrap().as_primitive::<arrow::datatypes::Float64Type>().value(0);
        assert_eq!(f("both_s"), 42.0 * 0.2);
        assert_eq!(f("can_s"), 8.0);
        assert_eq!(f("video_s"), 12.0);
        assert!(out.issues.is_empty());
    }

    #[test]
    fn a_drive_without_kinematics_is_reported_and_overlapping_files_named() {
        let stage = build("id: a\ntype: align\n");
        let drive = DriveCtx::new(0, "d", "/nonexistent");
        let out = Harness::new(stage.as_ref())
            .drive(&drive, &[(0, frames(&[0, S / 5, 2 * S / 5], "a.mp4")), (0, frames(&[S / 5, 2 * S / 5], "b.mp4"))]);
        let reasons: Vec<&str> = out.issues.iter().map(|i| i.reason.as_str()).collect();
        assert_eq!(reasons, vec!["video_overlap", "no_overlap"]);
        assert!(out.issues[1].message.contains("no usable CAN"), "{}", out.issues[1].message);
    }

    #[test]
    fn the_offset_comes_from_the_drive_file() {
        let tmp = tempfile::tempdir().unwrap();
        let drive = DriveCtx::new(0, "d", tmp.path());
        assert_eq!(drive_offset(&drive, "synth.json", 7).unwrap(), (7, OffsetSource::Pipeline));
        std::fs::write(tmp.path().join("synth.json"), r#"{"camera_offset_ns": -1200}"#).unwrap();
        assert_eq!(drive_offset(&drive, "synth.json", 7).unwrap(), (-1200, OffsetSource::File("synth.json".into())));
        std::fs::write(tmp.path().join("synth.json"), r#"{"camera_offset_ns": 1.5}"#).unwrap();
        assert!(drive_offset(&drive, "synth.json", 7).unwrap_err().contains("not an integer"));
    }
}

#[cfg(test)]
mod auto_tests {
    use super::*;
    use crate::stage::harness::Harness;

    // A drive whose frames show nothing to match: held on disk until its end, then given back
    // with the configured offset (fallback: configured), an `offset_not_found` row saying why,
    // and nothing left on disk.
    #[test]
    fn frames_wait_for_the_offset_and_a_doubtful_one_falls_back() {
        let tmp = tempfile::tempdir().unwrap();
        let node =
            crate::config::yaml::parse("id: a\ntype: align\noffset: auto\nfallback: configured\ncamera_offset_s: 1\n")
                .unwrap()
                .unwrap();
        let kp = Port::new("kinematics", TableKind::Kinematics, crate::can::kinematics::kinematics_schema());
        let (stage, _) = crate::config::with_test_ctx(serde_json::json!({"path": "."}), tmp.path(), |ctx| {
            parse(&node, ctx, &[&tests::frames_port(), &kp])
        });
        let stage = stage.expect("valid");
        let drive = DriveCtx::new(0, "d", "/nonexistent");
        let s = 1_000_000_000i64;
        let t: Vec<i64> = (0..=100).map(|i| i * s / 10).collect();
        let frames: Vec<i64> = (0..40).map(|i| s + i * s / 5).collect();
        let mut h = Harness::new(stage.as_ref());
        h.start(&drive);
        h.batch(&drive, 1, &tests::kin(&t, 50.0));
        for chunk in frames.chunks(8) {
            let out = h.batch(&drive, 0, &tests::frames(chunk, "f.mp4"));
            assert!(out.batches.is_empty(), "frames went out before the offset was known");
        }
        assert!(tmp.path().join(".spill").is_dir());
        let out = h.end(&drive);
        let labelled: Vec<&RecordBatch> = out.batches.iter().filter(|b| b.0 == 0).map(|b| &b.1).collect();
        assert_eq!(labelled.iter().map(|b| b.num_rows()).sum::<usize>(), 40);
        let can = labelled[0].column_by_name("can_time").unwrap().as_primitive::<TimestampNanosecondType>();
        assert_eq!(can.value(0), 0, "the configured offset (1 s) applied");
        let issue = out.issues.iter().find(|i| i.reason == Reason::OffsetNotFound).expect("offset_not_found");
        assert!(issue.message.contains("nothing to match"), "{}", issue.message);
        let align = out.batches.iter().find(|b| b.0 == 2).expect("an alignment row");
        let from = align.1.column_by_name("applied_from").unwrap().as_string::<i32>().value(0).to_string();
        assert_eq!(from, "pipeline");
        assert!(!tmp.path().join(".spill").exists(), "the held frames are left on disk");
    }
}
