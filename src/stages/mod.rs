//! The stage registry: every stage kind a pipeline can declare. A kind is one file here (its
//! configuration, validation and runtime, behind the traits of [`crate::stage`]) and one line
//! in [`registry`]; nothing else in the crate names it.

pub mod align;
pub mod augment;
pub mod can_decode;
pub mod can_read;
pub mod clip;
pub mod event_eval;
pub mod events;
pub mod filter;
pub mod infer;
pub mod label_grid;
pub mod lerobot_export;
pub mod parquet_sink;
pub mod sample;
pub mod score;
pub mod select;
pub mod split;
pub mod video_decode;

use std::sync::Arc;

use crate::config::Ctx;
use crate::config::yaml::Node;
use crate::stage::{InputSlot, Port, Stage};

/// Parses and validates a stage's keys against its resolved input ports (in slot order);
/// records problems and returns `None` on failure.
pub type ParseFn = fn(&Node, &mut Ctx<'_>, &[&Port]) -> Option<Arc<dyn Stage>>;

/// How a stage kind is read from a pipeline file.
pub struct StageKind {
    /// The `type:` name.
    pub name: &'static str,
    /// The inputs it takes (none: it reads the drives).
    pub inputs: &'static [InputSlot],
    /// Builds the stage from its keys.
    pub parse: ParseFn,
    /// The JSON Schema of its own keys (those besides `id`, `type`, `input` / `inputs`), for
    /// `dashflow pipeline-schema`.
    pub keys: KeysFn,
}

/// Writes the JSON Schema of a stage kind's keys (nested types go to the generator's
/// definitions).
pub type KeysFn = fn(&mut schemars::SchemaGenerator) -> schemars::Schema;

/// [`KeysFn`] of a kind whose keys deserialize into `T`.
pub fn keys_of<T: schemars::JsonSchema>(g: &mut schemars::SchemaGenerator) -> schemars::Schema {
    T::json_schema(g)
}

/// Every stage kind, in the order `dashflow validate` lists them.
pub fn registry() -> &'static [StageKind] {
    static KINDS: &[StageKind] = &[
        can_read::KIND,        // CAN logs -> frames
        video_decode::KIND,    // video files -> frames
        can_decode::KIND,      // frames -> signals, kinematics
        select::KIND,          // keep and rename columns
        filter::KIND,          // keep the rows with one of some values
        sample::KIND,          // keep every n-th row of each drive
        align::KIND,           // frames + kinematics -> labelled frames on the CAN clock, coverage
        label_grid::KIND,      // kinematics -> labels on a regular grid, coverage
        split::KIND,           // any table -> the same with each drive's `split`
        clip::KIND,            // labelled frames -> fixed windows inside usable blocks, clips
        augment::KIND,         // clips -> the same with flipped and time-reversed copies
        lerobot_export::KIND,  // clip frames -> a LeRobot v3.0 dataset
        infer::KIND,           // frames or clips -> the same with an ONNX model's outputs
        score::KIND,           // predictions beside labels -> predictions, metrics per clip
        events::KIND,          // kinematics, labels or predictions -> driving events
        event_eval::REFERENCE, // each drive's reference events file -> events
        event_eval::EVAL,      // found events + reference events -> matches (and a report)
        parquet_sink::KIND,    // any table -> Parquet
    ];
    KINDS
}

/// Names of all stage kinds.
pub fn kind_names() -> Vec<&'static str> {
    registry().iter().map(|k| k.name).collect()
}

/// A source stage's own file globs, or the pipeline's `drives` defaults when it gives none.
pub fn globs_or(own: &[String], defaults: &[String]) -> Vec<String> {
    if own.is_empty() { defaults.to_vec() } else { own.to_vec() }
}

/// A source's files of `drive` matching `globs`, in name order; an unreadable folder is an
/// `io_error` issue, a drive without such files a `none` issue (both name the drive's folder).
pub fn source_files(
    drive: &crate::stage::DriveCtx,
    globs: &globset::GlobSet,
    none: crate::stage::Reason,
    what: &str,
    out: &mut crate::stage::Out,
) -> Vec<std::path::PathBuf> {
    use crate::stage::{Issue, Reason};
    let files = crate::run::drive::drive_files(drive, globs).unwrap_or_else(|e| {
        out.issue(Issue::new(drive, Reason::IoError, e.to_string()).file(&drive.dir));
        Vec::new()
    });
    let (files, bad): (Vec<_>, Vec<_>) = files.into_iter().partition(|p| crate::run::drive::not_a_file(p).is_none());
    for p in &bad {
        let why = crate::run::drive::not_a_file(p).unwrap_or_default();
        out.issue(Issue::new(drive, Reason::IoError, format!("named like a {what} but {why}")).file(p));
    }
    if files.is_empty() && bad.is_empty() {
        out.issue(Issue::new(drive, none, format!("no {what} matches the stage's globs")).file(&drive.dir));
    }
    files
}

/// `#[serde(default = "super::yes")]`: a switch that is on unless the pipeline turns it off.
fn yes() -> bool {
    true
}

/// The position of a stage key's value (or of the stage) for a problem.
pub fn pos_of(node: &Node, key: &str) -> crate::config::yaml::Pos {
    node.get(key).map_or(node.pos, |(_, v)| v.pos)
}

/// The statistic a stage counts the rows it leaves out under (the summary's `filtered:` line):
/// `filtered/<stage id>`.
fn filtered_stat(node: &Node, default_id: &str) -> String {
    format!("filtered/{}", node.get("id").and_then(|(_, v)| v.as_str()).unwrap_or(default_id))
}

/// Passes on the rows of `batch` where `keep` holds (on output 0) and counts the others under
/// `stat`, so that nothing a stage leaves out is silent.
fn pass_kept(
    drive: &crate::stage::DriveCtx,
    batch: &arrow::array::RecordBatch,
    keep: &arrow::array::BooleanArray,
    stat: &str,
    out: &mut crate::stage::Out,
) {
    let kept = keep.true_count();
    if kept < batch.num_rows() {
        out.stat(stat, (batch.num_rows() - kept) as i64);
    }
    match arrow::compute::filter_record_batch(batch, keep) {
        Ok(b) if b.num_rows() > 0 => out.batch(0, b),
        Ok(_) => {}
        Err(e) => out.issue(crate::stage::Issue::new(
            drive,
            crate::stage::Reason::StageFailed,
            format!("{} rows lost: {e}", batch.num_rows()),
        )),
    }
}

/// Whether a number from a pipeline file is finite and above zero (NaN is not).
pub fn positive(x: f64) -> bool {
    x > 0.0 && x.is_finite()
}
