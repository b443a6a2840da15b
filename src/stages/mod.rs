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
use crate::stage::{Counter, InputSlot, Port, Report, Stage, StageCounts};

/// Parses and validates a stage's keys against its resolved input ports (in slot order);
/// records problems and returns `None` on failure.
pub type ParseFn = fn(&Node, &mut Ctx<'_>, &[&Port]) -> Option<Arc<dyn Stage>>;

/// How a stage kind is read from a pipeline file.
#[derive(Debug, Clone, Copy)]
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
    /// The counters of the run summary it counts (checked by [`check_counters`]).
    pub counters: &'static [&'static Counter],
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

/// Checks that no two counters of `kinds` share a name, so that no stage counts into what
/// another kind means by it: kinds that count the same thing share one `static`
/// ([`FILTERED`]). The error names both kinds.
pub fn check_counters(kinds: &[StageKind]) -> Result<(), String> {
    let mut seen: Vec<(&'static Counter, &str)> = Vec::new();
    for k in kinds {
        for &c in k.counters {
            match seen.iter().find(|(d, _)| d.name == c.name) {
                Some((d, other)) if !d.is(c) => {
                    return Err(format!(
                        "stage kinds `{other}` and `{}` both declare a counter `{}` (\"{}\", \"{}\"): share one or rename one",
                        k.name, c.name, d.about, c.about
                    ));
                }
                Some(_) => {}
                None => seen.push((c, k.name)),
            }
        }
    }
    Ok(())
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

/// Rows a stage left out (`filter`, `sample`, `events`' augmented copies).
pub static FILTERED: Counter = Counter { name: "filtered", about: "rows left out" };

/// The summary's `filtered:` line of a stage, and its part of the `filtered` field.
fn filtered_report(c: &StageCounts<'_>) -> Report {
    let mut r = Report::default();
    let n = c.get(&FILTERED);
    if n > 0 {
        r.line(format!("filtered:    {}: {n} rows left out", c.stage()));
    }
    let mut per = serde_json::Map::new();
    if n > 0 {
        per.insert(c.stage().to_string(), n.into());
    }
    r.field("filtered", per);
    r
}

/// Passes on the rows of `batch` where `keep` holds (on output 0) and counts the others as
/// [`FILTERED`], so that nothing a stage leaves out is silent.
fn pass_kept(
    drive: &crate::stage::DriveCtx,
    batch: &arrow::array::RecordBatch,
    keep: &arrow::array::BooleanArray,
    out: &mut crate::stage::Out,
) {
    let kept = keep.true_count();
    if kept < batch.num_rows() {
        out.count(&FILTERED, (batch.num_rows() - kept) as i64);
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

#[cfg(test)]
mod tests {
    use super::*;

    fn kind(name: &'static str, counters: &'static [&'static Counter]) -> StageKind {
        StageKind { name, inputs: &[], parse: |_, _, _| None, keys: keys_of::<()>, counters }
    }

    #[test]
    fn no_two_stage_kinds_declare_one_counter() {
        check_counters(registry()).unwrap();
        // A second `frames` of another meaning, in a kind of its own: refused, naming both.
        static VIDEO_FRAMES_TOO: Counter = Counter { name: "frames", about: "video frames" };
        static DECODER: &[&Counter] = &[&VIDEO_FRAMES_TOO];
        static THINNER: &[&Counter] = &[&FILTERED];
        let err = check_counters(&[can_read::KIND, kind("decoder", DECODER)]).unwrap_err();
        assert!(err.contains("`can_read` and `decoder` both declare a counter `frames`"), "{err}");
        // Or in the registry's own list.
        let mut kinds = registry().to_vec();
        kinds.push(kind("decoder", DECODER));
        assert!(check_counters(&kinds).is_err());
        // Kinds that count the same thing share the one declaration.
        check_counters(&[filter::KIND, sample::KIND, kind("thinner", THINNER)]).unwrap();
    }
}
