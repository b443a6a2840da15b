//! Table schemas and their contract files in `schemas/`: each written table's Arrow schema,
//! rendered in the type names pyarrow prints, so both Rust and Python tests can hold a written
//! file against the same contract.

use std::collections::HashMap;
use std::sync::{Arc, OnceLock};

use arrow::datatypes::{DataType, Field, Schema, SchemaRef, TimeUnit};

use crate::can::{kinematics::kinematics_schema, signals_schema, time_type};
use crate::video::Encoding;

/// Schema of the quarantine table: one row per bad file or bad part of a drive.
pub fn quarantine_schema() -> SchemaRef {
    static S: OnceLock<SchemaRef> = OnceLock::new();
    S.get_or_init(|| {
        Arc::new(Schema::new(vec![
            Field::new("file", DataType::Utf8, true),
            Field::new("stage", DataType::Utf8, false),
            Field::new("reason", DataType::Utf8, false),
            Field::new("message", DataType::Utf8, false),
            Field::new("bad_lines", DataType::UInt64, true),
        ]))
    })
    .clone()
}

macro_rules! table_kinds {
    ($($(#[doc = $doc:literal])* $variant:ident = $name:literal,)*) => {
        /// Every kind of table a stage's port carries. It owns the kind's name (the file name of
        /// its contract in `schemas/`), its contract schema, and what the run does with it beside
        /// writing it ([`TableKind::after_run`]); nothing outside this type matches on the names.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub enum TableKind {
            $($(#[doc = $doc])* $variant,)*
        }

        impl TableKind {
            /// Every kind, in the order of docs/TABLES.md.
            pub const ALL: &[TableKind] = &[$(TableKind::$variant,)*];

            /// Its name.
            pub fn name(self) -> &'static str {
                match self {
                    $(TableKind::$variant => $name,)*
                }
            }
        }
    };
}

table_kinds! {
    /// Raw CAN frames (`can_read`).
    CanFrames = "can_frames",
    /// Decoded signals, one row per signal value (`can_decode`).
    CanSignals = "can_signals",
    /// Decoded signals with their message and signal names.
    CanSignalsLabelled = "can_signals_labelled",
    /// The paper's kinematics, sparse on the CAN clock.
    Kinematics = "kinematics",
    /// Bad input, one row per bad file or part of a drive.
    Quarantine = "quarantine",
    /// Decoded video frames as RGB tensors.
    VideoFrames = "video_frames",
    /// Decoded video frames as JPEG or PNG images.
    VideoFramesEncoded = "video_frames_encoded",
    /// Frames on the CAN clock with their labels (`align`).
    LabelledFrames = "labelled_frames",
    /// Labels on a regular grid without frames (`label_grid`).
    Labels = "labels",
    /// Labelled frames cut into clips.
    ClipFrames = "clip_frames",
    /// Grid labels cut into clips.
    LabelClips = "label_clips",
    /// A row per clip.
    Clips = "clips",
    /// Seconds of video, CAN and both per drive.
    Coverage = "coverage",
    /// Camera offsets estimated from the data.
    Alignment = "alignment",
    /// Models' predictions per frame.
    Predictions = "predictions",
    /// The paper's scores per model and clip.
    Metrics = "metrics",
    /// Driving events.
    Events = "events",
    /// Found events against reference events.
    EventMatches = "event_matches",
    /// Where an events stage could see events.
    EventSpans = "event_spans",
    /// Frames of another kind cut into clips (no contract).
    Clipped = "clipped",
    /// A table whose columns a `select` stage chose or renamed (no contract).
    Selected = "selected",
}

/// What a run does with a table of a kind once every drive is committed, beside writing it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AfterRun {
    /// Nothing.
    Nothing,
    /// The benchmark report beside it (`sinks::bench`).
    BenchReport,
    /// The event evaluation report beside it (`sinks::event_report`).
    EventReport,
}

impl TableKind {
    /// The kind of a name.
    pub fn named(name: &str) -> Option<TableKind> {
        Self::ALL.iter().copied().find(|k| k.name() == name)
    }

    /// The kinds with a contract file in `schemas/`.
    pub fn contracted() -> impl Iterator<Item = TableKind> {
        Self::ALL.iter().copied().filter(|k| k.contract().is_some())
    }

    /// The schema its contract holds (`None`: a kind without a contract).
    pub fn contract(self) -> Option<SchemaRef> {
        use TableKind as K;
        Some(match self {
            K::CanFrames => crate::can::frames_schema(),
            K::CanSignals => signals_schema(),
            K::CanSignalsLabelled => crate::can::labelled_signals_schema(),
            K::Kinematics => kinematics_schema(),
            K::Quarantine => quarantine_schema(),
            K::VideoFrames => default_frames_schema(),
            K::VideoFramesEncoded => encoded_frames_schema(256, 256, Encoding::Jpeg),
            K::LabelledFrames => Arc::new(labelled_frames_schema(&default_frames_schema())),
            K::Labels => grid_schema(5.0),
            K::ClipFrames => Arc::new(clipped_schema(&labelled_frames_schema(&default_frames_schema()))),
            K::LabelClips => Arc::new(clipped_schema(&grid_schema(5.0))),
            K::Clips => clips_schema(false),
            K::Coverage => coverage_schema(),
            K::Alignment => alignment_schema(),
            K::Predictions => predictions_schema(false),
            K::Metrics => crate::domain::metrics::metrics_schema(),
            K::Events => events_schema(),
            K::EventMatches => event_matches_schema(),
            K::EventSpans => event_spans_schema(),
            K::Clipped | K::Selected => return None,
        })
    }

    /// The kind of its rows cut into clips (`clip`).
    pub fn clipped(self) -> TableKind {
        match self {
            TableKind::LabelledFrames => TableKind::ClipFrames,
            TableKind::Labels => TableKind::LabelClips,
            _ => TableKind::Clipped,
        }
    }

    /// Decoded video frames (counted in the progress line as frames).
    pub fn is_video_frames(self) -> bool {
        matches!(self, TableKind::VideoFrames | TableKind::VideoFramesEncoded)
    }

    /// What the run does with it after the last drive.
    pub fn after_run(self) -> AfterRun {
        match self {
            TableKind::Metrics => AfterRun::BenchReport,
            TableKind::EventMatches => AfterRun::EventReport,
            _ => AfterRun::Nothing,
        }
    }
}

impl std::fmt::Display for TableKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Schema of the frames table of encoded images: `image` (binary) instead of `pixels`, with the
/// format and shape in the field's metadata.
pub fn encoded_frames_schema(height: u32, width: u32, encoding: Encoding) -> SchemaRef {
    let format = if encoding == Encoding::Png { "png" } else { "jpeg" };
    let image = Field::new("image", DataType::Binary, false).with_metadata(HashMap::from([
        ("dashflow.image_format".to_string(), format.to_string()),
        ("dashflow.shape".to_string(), format!("[{height},{width},3]")),
    ]));
    let base = frames_schema(height, width);
    let mut fields: Vec<Field> = base.fields()[..5].iter().map(|f| f.as_ref().clone()).collect();
    fields.push(image);
    fields.push(file_fault_field());
    fields.push(frame_fault_field());
    Arc::new(Schema::new(fields))
}

/// The frames schema for a spec.
pub fn schema_for(height: u32, width: u32, encoding: Encoding) -> SchemaRef {
    match encoding {
        Encoding::Tensor => frames_schema(height, width),
        _ => encoded_frames_schema(height, width, encoding),
    }
}

/// Schema of the frames table for `height x width` RGB frames: `pixels` holds each frame's
/// `H * W * 3` bytes (row-major [H, W, 3], RGB) as one `fixed_size_binary` value, its shape in
/// the field's metadata (`dashflow.shape`).
pub fn frames_schema(height: u32, width: u32) -> SchemaRef {
    let n = (height * width * 3) as i32;
    // One fixed-size value per frame. As a list of uint8 (the storage of Arrow's
    // `arrow.fixed_shape_tensor`), Parquet stores every byte as a 32-bit value with its own
    // repetition and definition level: 10 times the CPU to write (8.1 against 0.8 ms per
    // 256 x 256 frame) and 43 % larger files. Readers view the bytes as [H, W, 3] without a copy.
    let pixels = Field::new("pixels", DataType::FixedSizeBinary(n), false).with_metadata(HashMap::from([
        ("dashflow.shape".to_string(), format!("[{height},{width},3]")),
        ("dashflow.pixel_format".to_string(), "rgb24".to_string()),
    ]));
    Arc::new(Schema::new(vec![
        Field::new("source_file", DataType::Utf8, false),
        Field::new("frame_index", DataType::UInt64, false),
        Field::new("pts_ns", DataType::Int64, false),
        Field::new("decoded_pts_ns", DataType::Int64, false),
        Field::new("time", time_type(), true),
        pixels,
        file_fault_field(),
        frame_fault_field(),
    ]))
}

/// `file_fault`: null, or the reason code of the fault the frame's source file ended with
/// (the frames decoded before a mid-stream fault are kept and flagged; the sink fills it in
/// when the drive is committed).
fn file_fault_field() -> Field {
    Field::new("file_fault", DataType::Utf8, true)
}

/// `frame_fault`: null for a clean picture of the row's time, else why not: `decode_errors`
/// (decoded after decoder errors, until the next key frame) or `frozen` (the frame shown is
/// more than three source frame periods older than the row's time: frames dropped by the
/// decoder, or a stream that stopped updating).
fn frame_fault_field() -> Field {
    Field::new("frame_fault", DataType::Utf8, true)
}

/// The contract schema (default 256 x 256).
pub fn default_frames_schema() -> SchemaRef {
    static S: OnceLock<SchemaRef> = OnceLock::new();
    S.get_or_init(|| frames_schema(256, 256)).clone()
}

/// Schema of the labelled frames (`align`): a frames schema with `can_time` and the label
/// columns.
pub fn labelled_frames_schema(frames: &Schema) -> Schema {
    let mut fields: Vec<Field> = frames.fields().iter().map(|f| f.as_ref().clone()).collect();
    fields.push(Field::new("can_time", time_type(), true));
    fields.extend(crate::domain::labels::label_fields());
    Schema::new_with_metadata(fields, frames.metadata().clone())
}

/// A schema with the columns `clip` adds.
pub fn clipped_schema(frames: &Schema) -> Schema {
    let mut fields: Vec<Field> = frames.fields().iter().map(|f| f.as_ref().clone()).collect();
    fields.extend(clip_fields());
    Schema::new_with_metadata(fields, frames.metadata().clone())
}

/// Schema of the coverage table: one row per drive.
pub fn coverage_schema() -> SchemaRef {
    static S: OnceLock<SchemaRef> = OnceLock::new();
    S.get_or_init(|| {
        Arc::new(Schema::new(vec![
            Field::new("camera_offset_ns", DataType::Int64, true),
            Field::new("offset_from", DataType::Utf8, false),
            Field::new("frames", DataType::UInt64, false),
            Field::new("labelled_frames", DataType::UInt64, false),
            Field::new("video_start", time_type(), true),
            Field::new("video_end", time_type(), true),
            Field::new("can_start", time_type(), true),
            Field::new("can_end", time_type(), true),
            Field::new("video_s", DataType::Float64, false),
            Field::new("can_s", DataType::Float64, false),
            Field::new("both_s", DataType::Float64, false),
            Field::new("blocks", DataType::UInt32, false),
            Field::new("longest_block_s", DataType::Float64, false),
        ]))
    })
    .clone()
}

/// The columns `clip` adds to each frame.
pub fn clip_fields() -> Vec<Field> {
    vec![
        Field::new("clip_id", DataType::Utf8, false),
        Field::new("clip_frame", DataType::UInt32, false),
        Field::new("augmentation", DataType::Utf8, true),
        Field::new("origin_clip", DataType::Utf8, true),
    ]
}

/// Schema of the clips table (with `split` when the frames carry one).
pub fn clips_schema(with_split: bool) -> SchemaRef {
    static S: OnceLock<[SchemaRef; 2]> = OnceLock::new();
    let both = S.get_or_init(|| {
        let make = |split: bool| {
            let mut f = vec![Field::new("clip_id", DataType::Utf8, false)];
            if split {
                f.push(Field::new("split", DataType::Utf8, false));
            }
            f.extend([
                Field::new("start_can_time", time_type(), false),
                Field::new("end_can_time", time_type(), false),
                Field::new("start_time", time_type(), true),
                Field::new("end_time", time_type(), true),
                Field::new("frame_count", DataType::UInt32, false),
                Field::new("labelled_frames", DataType::UInt32, false),
                Field::new("label_coverage", DataType::Float64, false),
                Field::new("lead_frames", DataType::UInt32, false),
                Field::new("augmentation", DataType::Utf8, true),
                Field::new("origin_clip", DataType::Utf8, true),
            ]);
            Arc::new(Schema::new(f))
        };
        [make(false), make(true)]
    });
    both[with_split as usize].clone()
}

/// Schema of the grid: `can_time` and the label columns, the rate in the metadata.
pub fn grid_schema(fps: f64) -> SchemaRef {
    let mut fields = vec![Field::new("can_time", time_type(), false)];
    fields.extend(crate::domain::labels::label_fields());
    let meta = HashMap::from([("dashflow.fps".to_string(), fps.to_string())]);
    Arc::new(Schema::new_with_metadata(fields, meta))
}

/// Schema of the alignment table: one row per drive, the camera offset estimated from the data
/// (`offset: auto`) and the one applied.
pub fn alignment_schema() -> SchemaRef {
    static S: OnceLock<SchemaRef> = OnceLock::new();
    S.get_or_init(|| {
        Arc::new(Schema::new(vec![
            Field::new("estimated_offset_ns", DataType::Int64, true),
            Field::new("confidence", DataType::Float64, false),
            Field::new("peak", DataType::Float64, false),
            Field::new("signals", DataType::Utf8, false),
            Field::new("motion_s", DataType::Float64, false),
            Field::new("drift_ns_per_s", DataType::Float64, true),
            Field::new("configured_offset_ns", DataType::Int64, false),
            Field::new("applied_offset_ns", DataType::Int64, true),
            Field::new("applied_from", DataType::Utf8, false),
        ]))
    })
    .clone()
}

/// Schema of the predictions table: a row per model and frame of a clip, the model's five
/// attributes in the labels' units (lead present from its logit), beside the frame's key.
pub fn predictions_schema(with_split: bool) -> SchemaRef {
    static S: OnceLock<[SchemaRef; 2]> = OnceLock::new();
    let both = S.get_or_init(|| {
        let make = |split: bool| {
            let mut f = Vec::new();
            if split {
                f.push(Field::new("split", DataType::Utf8, false));
            }
            f.extend([
                Field::new("clip_id", DataType::Utf8, false),
                Field::new("clip_frame", DataType::UInt32, false),
                Field::new("can_time", time_type(), true),
                Field::new("model", DataType::Utf8, false),
                Field::new("speed_kmh", DataType::Float64, true),
                Field::new("yaw_rate_dps", DataType::Float64, true),
                Field::new("lead_present", DataType::Boolean, true),
                Field::new("lead_present_logit", DataType::Float64, true),
                Field::new("lead_distance_m", DataType::Float64, true),
                Field::new("lead_rel_speed_kmh", DataType::Float64, true),
                Field::new("lead_rel_speed_class", DataType::Utf8, true),
            ]);
            Arc::new(Schema::new(f))
        };
        [make(false), make(true)]
    });
    both[with_split as usize].clone()
}

/// Schema of the events table: a row per event found by a rule (or, from a reference file, per
/// scripted event), on the CAN clock.
pub fn events_schema() -> SchemaRef {
    static S: OnceLock<SchemaRef> = OnceLock::new();
    S.get_or_init(|| {
        Arc::new(Schema::new(vec![
            Field::new("event", DataType::Utf8, false),
            Field::new("start", time_type(), false),
            Field::new("end", time_type(), false),
            Field::new("duration_s", DataType::Float64, false),
            Field::new("peak", DataType::Float64, true),
            Field::new("peak_signal", DataType::Utf8, true),
            Field::new("source", DataType::Utf8, false),
            Field::new("rule_set", DataType::Utf8, false),
            Field::new("open_start", DataType::Boolean, false),
            Field::new("open_end", DataType::Boolean, false),
            Field::new("clips", DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))), true),
            Field::new("score", DataType::Float64, true),
            Field::new("suppressed", DataType::UInt32, false),
            Field::new("suppressed_events", DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))), true),
            Field::new("runner_up_score", DataType::Float64, true),
            Field::new("negative", DataType::Boolean, false),
        ]))
    })
    .clone()
}

/// Schema of the observed spans of an `events` stage: per source, the stretches of the CAN
/// clock where every signal its rules read was known (where an event could be seen).
pub fn event_spans_schema() -> SchemaRef {
    static S: OnceLock<SchemaRef> = OnceLock::new();
    S.get_or_init(|| {
        Arc::new(Schema::new(vec![
            Field::new("source", DataType::Utf8, false),
            Field::new("start", time_type(), false),
            Field::new("end", time_type(), false),
        ]))
    })
    .clone()
}

/// Schema of the event matches table: found events against reference events, a row per match,
/// per event found and not in the reference (`spurious`; `negative` names the manoeuvre it
/// falls on where the reference has one there), per reference event not found (`missed`), per
/// reference event whose start or end the found events' source did not observe (`unobserved`:
/// not scored), and per negative manoeuvre of the reference (`negative`, with the first found
/// event on it if any).
pub fn event_matches_schema() -> SchemaRef {
    static S: OnceLock<SchemaRef> = OnceLock::new();
    S.get_or_init(|| {
        Arc::new(Schema::new(vec![
            Field::new("event", DataType::Utf8, false),
            Field::new("source", DataType::Utf8, false),
            Field::new("reference", DataType::Utf8, false),
            Field::new("outcome", DataType::Utf8, false),
            Field::new("found_start", time_type(), true),
            Field::new("found_end", time_type(), true),
            Field::new("reference_start", time_type(), true),
            Field::new("reference_end", time_type(), true),
            Field::new("start_error_s", DataType::Float64, true),
            Field::new("end_error_s", DataType::Float64, true),
            Field::new("iou", DataType::Float64, true),
            Field::new("within_tolerance", DataType::Boolean, true),
            Field::new("negative", DataType::Utf8, true),
        ]))
    })
    .clone()
}

/// The pyarrow name of an Arrow type (`timestamp[ns, tz=UTC]`, `dictionary<values=string, ...>`).
pub fn type_name(t: &DataType) -> String {
    match t {
        DataType::Boolean => "bool".into(),
        DataType::Int8 => "int8".into(),
        DataType::Int16 => "int16".into(),
        DataType::Int32 => "int32".into(),
        DataType::Int64 => "int64".into(),
        DataType::UInt8 => "uint8".into(),
        DataType::UInt16 => "uint16".into(),
        DataType::UInt32 => "uint32".into(),
        DataType::UInt64 => "uint64".into(),
        DataType::Float32 => "float".into(),
        DataType::Float64 => "double".into(),
        DataType::Utf8 => "string".into(),
        DataType::LargeUtf8 => "large_string".into(),
        DataType::Binary => "binary".into(),
        DataType::Timestamp(unit, tz) => {
            let u = match unit {
                TimeUnit::Second => "s",
                TimeUnit::Millisecond => "ms",
                TimeUnit::Microsecond => "us",
                TimeUnit::Nanosecond => "ns",
            };
            match tz {
                Some(tz) => format!("timestamp[{u}, tz={tz}]"),
                None => format!("timestamp[{u}]"),
            }
        }
        DataType::Dictionary(k, v) => {
            format!("dictionary<values={}, indices={}, ordered=0>", type_name(v), type_name(k))
        }
        DataType::FixedSizeBinary(n) => format!("fixed_size_binary[{n}]"),
        DataType::FixedSizeList(f, n) => format!("fixed_size_list<{}: {}>[{n}]", f.name(), type_name(f.data_type())),
        DataType::List(f) => format!("list<{}: {}>", f.name(), type_name(f.data_type())),
        other => format!("{other:?}"),
    }
}

/// The pyarrow name of a field's type, extension types included.
pub fn field_type_name(f: &Field) -> String {
    let md = f.metadata();
    match (md.get("ARROW:extension:name").map(String::as_str), md.get("ARROW:extension:metadata"), f.data_type()) {
        (Some("arrow.fixed_shape_tensor"), Some(meta), DataType::FixedSizeList(item, _)) => {
            let shape = serde_json::from_str::<serde_json::Value>(meta)
                .ok()
                .and_then(|v| v.get("shape").cloned())
                .map(|s| s.to_string())
                .unwrap_or_default();
            format!("extension<arrow.fixed_shape_tensor[value_type={}, shape={shape}]>", type_name(item.data_type()))
        }
        _ => type_name(f.data_type()),
    }
}

/// The contract JSON of a schema (what `schemas/<table>.json` holds).
pub fn contract_json(kind: TableKind, schema: &Schema) -> String {
    let table = kind.name();
    let fields: Vec<serde_json::Value> = schema
        .fields()
        .iter()
        .map(|f| serde_json::json!({"name": f.name(), "type": field_type_name(f), "nullable": f.is_nullable()}))
        .collect();
    // The shipped dataset pipeline writes clips with the split above the drive.
    let hive: &[&str] = if kind.split_above_drive() { &["split", "drive"] } else { &["drive"] };
    let v = serde_json::json!({"table": table, "partitioning": {"hive": hive}, "fields": fields});
    serde_json::to_string_pretty(&v).expect("json") + "\n"
}

impl TableKind {
    /// What a table of the kind holds, one sentence.
    pub fn about(self) -> &'static str {
        use TableKind as K;
        match self {
            K::CanFrames => "One row per CAN frame read from the logs (`can_read`).",
            K::CanSignals => "One row per decoded signal value (`can_decode`'s long signals table).",
            K::CanSignalsLabelled => {
                "The signals table with `label`: the DBC value table's name of each value (`choices: true`)."
            }
            K::Kinematics => {
                "The paper's kinematics: a row per CAN frame that carries one of the five labels, the others null (`can_decode` with `kinematics:`)."
            }
            K::Quarantine => {
                "Every problem met, a row each: the file, the stage, the reason's stable name and a message (written by every run)."
            }
            K::VideoFrames => {
                "Decoded frames: source file, times, the frame index and the RGB pixels as one fixed-size binary value per frame (`video_decode`)."
            }
            K::VideoFramesEncoded => "Decoded frames as JPEG or PNG images (`encoding: jpeg|png`).",
            K::LabelledFrames => "Frames on the CAN clock with the five labels and their quality columns (`align`).",
            K::Labels => "The five labels on a regular grid of the CAN clock, from CAN alone (`label_grid`).",
            K::ClipFrames => {
                "The frames of each clip, in clip order, with their labels, split and augmentation (`clip`, `augment`: the dataset's `frames`)."
            }
            K::LabelClips => "Label-only clips from CAN alone (`label_grid` then `clip`).",
            K::Clips => {
                "One row per clip: its span on both clocks, frames, label coverage, augmentation (`clip`, `augment`)."
            }
            K::Coverage => {
                "One row per drive: the camera offset applied, seconds of video, CAN and both, blocks (`align`, `label_grid`)."
            }
            K::Alignment => {
                "One row per drive: the camera offset estimated from the data, its confidence and what was applied (`align` with `offset: auto`)."
            }
            K::Predictions => {
                "A row per model and frame: the five attributes predicted, beside the clip and CAN time (`score`)."
            }
            K::Metrics => {
                "A row per model and clip: the paper's errors and accuracies, and the labels' moments and class counts the mean predictor is scored from (`score`; its sink writes the report)."
            }
            K::Events => {
                "One row per driving event: type, start, end, peak, source, rule set (`events`, `event_reference`)."
            }
            K::EventMatches => {
                "Found events against reference events: hit, spurious, missed or unobserved, with errors (`event_eval`)."
            }
            K::EventSpans => {
                "Per source, the spans where every signal the rules read was known (`events`' `observed`)."
            }
            K::Clipped => "Frames of another kind cut into clips.",
            K::Selected => "The columns a `select` stage chose or renamed.",
        }
    }

    /// The shipped dataset pipeline writes its clips with the split above the drive.
    pub fn split_above_drive(self) -> bool {
        matches!(self, TableKind::ClipFrames | TableKind::LabelClips | TableKind::Clips)
    }
}

/// docs/TABLES.md: every table kind with what it holds, its partitioning and its columns (name,
/// type, nullable), from the schemas the stages write.
pub fn tables_markdown() -> String {
    let mut out = String::from(
        "<!-- Generated by `dashflow schema --markdown` from the schemas the stages write; a test checks it is current. -->\n",
    );
    for kind in TableKind::contracted() {
        let s = kind.contract().expect("a contracted kind");
        let hive = if kind.split_above_drive() { "split=S/drive=D" } else { "drive=D" };
        out.push_str(&format!(
            "\n## `{kind}`\n\n{}\n\nPartitioned `{hive}/`; contract: `schemas/{kind}.json`.\n\n| column | type | nullable |\n|---|---|---|\n",
            kind.about()
        ));
        for f in s.fields() {
            out.push_str(&format!(
                "| `{}` | `{}` | {} |\n",
                f.name(),
                field_type_name(f),
                if f.is_nullable() { "yes" } else { "no" }
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_table_kind_has_its_own_name_and_the_contracted_ones_a_schema() {
        let mut names: Vec<&str> = TableKind::ALL.iter().map(|k| k.name()).collect();
        for k in TableKind::ALL {
            assert_eq!(TableKind::named(k.name()), Some(*k));
        }
        names.sort();
        names.dedup();
        assert_eq!(names.len(), TableKind::ALL.len(), "two kinds share a name");
        assert_eq!(TableKind::contracted().count(), TableKind::ALL.len() - 2, "all but clipped and selected");
        assert_eq!(TableKind::named("no_such_table"), None);
        assert_eq!(TableKind::LabelledFrames.clipped(), TableKind::ClipFrames);
        assert_eq!(TableKind::VideoFrames.clipped(), TableKind::Clipped);
        assert_eq!(TableKind::Metrics.after_run(), AfterRun::BenchReport);
        assert_eq!(TableKind::EventMatches.after_run(), AfterRun::EventReport);
    }
}
