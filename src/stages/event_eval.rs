//! The evaluation of found events against reference events: `event_reference` reads each
//! drive's reference events from a file of its folder (the generated drives' `events.parquet`:
//! `event`, `start`, `end`) as an events table, and `event_eval` matches the events of its
//! `found` input to those of its `reference` input (a reference file, or events found from CAN
//! when the found ones come from a model) drive by drive. Its `observed` input is the `events`
//! stage's spans where every signal its rules read was known: a reference event whose start or
//! end lies outside them (a logger dropout, a cut log, frames outside clips) could not be seen,
//! so it is `unobserved`, not scored.
//!
//! ```yaml
//! - id: script
//!   type: event_reference
//!   file: events.parquet         # in each drive's folder
//!   source: script               # the reference's name in the matches table
//! - id: eval
//!   type: event_eval
//!   inputs: { found: events, reference: script, observed: events.observed }
//!   tolerance_s: 0.5             # start and end errors counted as on time
//! ```
//!
//! Within a drive, a found event and a reference event of the same type match where they
//! overlap in time, one to one, the pairs with the largest intersection over union first. The
//! `event_matches` table has a row per match (`hit`, with its start and end errors and whether
//! both are within the tolerance), per found event without a match (`spurious`), per
//! reference event without one (`missed`), and per reference event not observed
//! (`unobserved`, with the found event matched to it if any), for each source of the found
//! events. A Parquet sink
//! of it writes, after the run, `_summary.parquet`, `_report.md` and `_report.json` beside it:
//! per source and event type, precision, recall and the start and end errors
//! ([`crate::sinks::event_report`]).

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, BooleanArray, Float64Array, ListArray, RecordBatch, StringArray,
    TimestampNanosecondArray, UInt32Array,
};
use arrow::datatypes::{DataType, TimestampNanosecondType};
use serde::Deserialize;

use super::StageKind;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::domain::schema::TableKind;
pub use crate::domain::schema::{event_matches_schema, events_schema};
use crate::stage::{
    DriveCtx, InputMode, InputSlot, Instance, Issue, Operator, Out, Port, Progress, Reason, Source, Stage, WorkerCtx,
};

/// The registry entry of the reference reader.
pub const REFERENCE: StageKind = StageKind {
    name: "event_reference",
    inputs: &[],
    parse: parse_reference,
    keys: super::keys_of::<ReferenceSpec>,
    counters: &[],
};

/// The registry entry of the evaluation.
pub const EVAL: StageKind = StageKind {
    name: "event_eval",
    inputs: &[
        InputSlot { name: "found", tables: Some(&[TableKind::Events]), mode: InputMode::Streamed },
        InputSlot { name: "reference", tables: Some(&[TableKind::Events]), mode: InputMode::Buffered },
        InputSlot { name: "observed", tables: Some(&[TableKind::EventSpans]), mode: InputMode::Buffered },
    ],
    parse: parse_eval,
    keys: super::keys_of::<EvalSpec>,
    counters: &[],
};

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct ReferenceSpec {
    /// The reference events file in each drive's folder (`event`, `start`, `end`).
    #[serde(default = "default_file")]
    file: String,
    /// The reference's name in the matches table.
    #[serde(default = "default_source")]
    source: String,
}

fn default_file() -> String {
    "events.parquet".into()
}

fn default_source() -> String {
    "script".into()
}

fn parse_reference(node: &Node, ctx: &mut Ctx<'_>, _inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: ReferenceSpec = stage_config(node, ctx.problems)?;
    if spec.file.is_empty() || std::path::Path::new(&spec.file).is_absolute() {
        ctx.problems.at(super::pos_of(node, "file"), "`file` is a file name inside each drive's folder");
        return None;
    }
    Some(Arc::new(Reference { spec, ports: [Port::new("events", TableKind::Events, events_schema())] }))
}

/// The validated reference reader.
#[derive(Debug)]
pub struct Reference {
    spec: ReferenceSpec,
    ports: [Port; 1],
}

impl Stage for Reference {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Source(Box::new(ReferenceSource { spec: self.spec.clone(), pending: None }))
    }
}

struct ReferenceSource {
    spec: ReferenceSpec,
    pending: Option<PathBuf>,
}

impl Source for ReferenceSource {
    fn start_drive(&mut self, drive: &DriveCtx, _out: &mut Out) {
        self.pending = Some(drive.dir.join(&self.spec.file));
    }

    fn poll(&mut self, drive: &DriveCtx, _budget: usize, out: &mut Out) -> Progress {
        let Some(path) = self.pending.take() else { return Progress::Done };
        match read_reference(&path, &self.spec.source) {
            Ok(b) => out.batch(0, b),
            Err(e) => out.issue(Issue::new(drive, Reason::IoError, format!("reference events: {e}")).file(&path)),
        }
        Progress::Done
    }
}

/// A reference file (`event`, `start`, `end`) as an events table.
pub fn read_reference(path: &std::path::Path, source: &str) -> Result<RecordBatch, String> {
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| e.to_string())?;
    let (mut event, mut start, mut end, mut negative) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for b in reader {
        let b = b.map_err(|e| e.to_string())?;
        let col = |n: &str, t: &DataType| {
            let c = b.column_by_name(n).ok_or_else(|| format!("no column `{n}`"))?;
            arrow::compute::cast(c, t).map_err(|e| format!("column `{n}`: {e}"))
        };
        let ts = DataType::Timestamp(arrow::datatypes::TimeUnit::Nanosecond, Some("UTC".into()));
        let (e, s, x) = (col("event", &DataType::Utf8)?, col("start", &ts)?, col("end", &ts)?);
        // Optional: manoeuvres that are no event of the rules (an S-bend, creeping in a queue).
        let neg = match b.column_by_name("negative") {
            Some(_) => Some(col("negative", &DataType::Boolean)?),
            None => None,
        };
        for i in 0..b.num_rows() {
            if e.is_null(i) || s.is_null(i) || x.is_null(i) {
                return Err(format!("row {i} has a null event, start or end"));
            }
            negative.push(neg.as_ref().is_some_and(|n| n.is_valid(i) && n.as_boolean().value(i)));
            event.push(e.as_string::<i32>().value(i).to_string());
            start.push(s.as_primitive::<TimestampNanosecondType>().value(i));
            end.push(x.as_primitive::<TimestampNanosecondType>().value(i));
        }
    }
    let n = event.len();
    let ts = |v: &[i64]| Arc::new(TimestampNanosecondArray::from(v.to_vec()).with_timezone("UTC")) as ArrayRef;
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(event)),
        ts(&start),
        ts(&end),
        Arc::new(Float64Array::from_iter_values(start.iter().zip(&end).map(|(a, b)| (b - a) as f64 / 1e9))),
        Arc::new(Float64Array::from(vec![None; n])),
        Arc::new(StringArray::from(vec![None::<&str>; n])),
        Arc::new(StringArray::from(vec![source; n])),
        Arc::new(StringArray::from(vec![
            format!("file:{}", path.file_name().unwrap_or_default().to_string_lossy());
            n
        ])),
        Arc::new(BooleanArray::from(vec![false; n])),
        Arc::new(BooleanArray::from(vec![false; n])),
        Arc::new(ListArray::new_null(Arc::new(arrow::datatypes::Field::new("item", DataType::Utf8, true)), n)),
        Arc::new(Float64Array::from(vec![None; n])),
        Arc::new(UInt32Array::from(vec![0; n])),
        Arc::new(ListArray::new_null(Arc::new(arrow::datatypes::Field::new("item", DataType::Utf8, true)), n)),
        Arc::new(Float64Array::from(vec![None; n])),
        Arc::new(BooleanArray::from(negative)),
    ];
    RecordBatch::try_new(events_schema(), cols).map_err(|e| e.to_string())
}

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct EvalSpec {
    /// Start and end errors up to this many seconds count as on time.
    #[serde(default = "default_tolerance")]
    tolerance_s: f64,
}

fn default_tolerance() -> f64 {
    0.5
}

fn parse_eval(node: &Node, ctx: &mut Ctx<'_>, _inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: EvalSpec = stage_config(node, ctx.problems)?;
    if !(spec.tolerance_s >= 0.0 && spec.tolerance_s.is_finite()) {
        ctx.problems.at(super::pos_of(node, "tolerance_s"), "`tolerance_s` must be 0 or more");
        return None;
    }
    Some(Arc::new(Eval {
        tolerance_ns: (spec.tolerance_s * 1e9).round() as i64,
        ports: [Port::new("matches", TableKind::EventMatches, event_matches_schema())],
    }))
}

/// The validated evaluation.
#[derive(Debug)]
pub struct Eval {
    tolerance_ns: i64,
    ports: [Port; 1],
}

impl Stage for Eval {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(EvalOp { tolerance_ns: self.tolerance_ns, drives: HashMap::new() }))
    }
}

/// An event: type, source, start, end.
#[derive(Debug, Clone, PartialEq)]
pub struct Ev {
    /// Type.
    pub event: String,
    /// Source.
    pub source: String,
    /// Start, ns.
    pub start: i64,
    /// End, ns.
    pub end: i64,
    /// A manoeuvre that is no event of the rules (a reference's negative).
    pub negative: bool,
}

/// The events of an events-table batch.
pub fn events_of(b: &RecordBatch) -> Vec<Ev> {
    let s = |i: usize| b.column(i).as_string::<i32>().clone();
    let t = |i: usize| b.column(i).as_primitive::<TimestampNanosecondType>().clone();
    let (event, start, end, source) = (s(0), t(1), t(2), s(6));
    let negative = b.column_by_name("negative").map(|c| c.as_boolean().clone());
    (0..b.num_rows())
        .map(|i| Ev {
            event: event.value(i).into(),
            source: source.value(i).into(),
            start: start.value(i),
            end: end.value(i),
            negative: negative.as_ref().is_some_and(|n| n.is_valid(i) && n.value(i)),
        })
        .collect()
}

/// One row of the matches table.
#[derive(Debug, Clone, PartialEq)]
pub struct Match {
    /// Type.
    pub event: String,
    /// The found events' source.
    pub source: String,
    /// The reference's source.
    pub reference: String,
    /// The found event.
    pub found: Option<(i64, i64)>,
    /// The reference event.
    pub truth: Option<(i64, i64)>,
    /// Whether the source observed the reference event's start and end.
    pub observed: bool,
    /// A row of a negative (`truth`; `found` the first event of the source on it, if any), or
    /// of a spurious event that falls on one: the negative manoeuvre.
    pub negative: Option<String>,
}

impl Match {
    /// `hit`, `spurious`, `missed`, `unobserved` or `negative` (a row per negative manoeuvre).
    pub fn outcome(&self) -> &'static str {
        match (self.found, self.truth) {
            _ if self.negative.is_some() && self.truth.is_some() => "negative",
            _ if !self.observed => "unobserved",
            (Some(_), Some(_)) => "hit",
            (Some(_), None) => "spurious",
            _ => "missed",
        }
    }
}

fn iou(a: (i64, i64), b: (i64, i64)) -> f64 {
    let inter = (a.1.min(b.1) - a.0.max(b.0)).max(0) as f64;
    let union = (a.1.max(b.1) - a.0.min(b.0)).max(1) as f64;
    inter / union
}

/// Matches `found` (any sources) to `truth` within a drive: per found source and type, pairs
/// that overlap, one to one, by intersection over union. `observed` holds each source's spans
/// where it could see events: a reference event whose start or end it did not see, and a found
/// event without a match that overlaps such a reference event (of any type), are `unobserved`.
pub fn match_events(found: &[Ev], truth: &[Ev], observed: &BTreeMap<String, Vec<(i64, i64)>>) -> Vec<Match> {
    let reference = truth.first().map_or("reference", |t| t.source.as_str());
    let (negatives, truth): (Vec<Ev>, Vec<Ev>) = truth.iter().cloned().partition(|t| t.negative);
    let mut out = match_positives(found, &truth, reference, observed);
    on_negatives(&mut out, found, &negatives, reference);
    out.sort_by_key(|m| (m.source.clone(), m.truth.or(m.found), m.event.clone()));
    out
}

/// The negatives' rows: per source of the found events, a row per negative manoeuvre (with the
/// first found event on it), and the spurious events that fall on one marked with it.
fn on_negatives(out: &mut Vec<Match>, found: &[Ev], negatives: &[Ev], reference: &str) {
    let on = |a: (i64, i64), n: &Ev| a.0 < n.end && n.start < a.1;
    for m in out.iter_mut().filter(|m| m.truth.is_none() && m.observed) {
        let f = m.found.expect("a spurious row has its found event");
        m.negative = negatives.iter().find(|n| on(f, n)).map(|n| n.event.clone());
    }
    // The spurious events on each (an event of the reference overlapping one, such as the stop
    // a creep is part of, is no false alarm).
    let spurious: Vec<(String, (i64, i64))> =
        out.iter().filter(|m| m.negative.is_some()).map(|m| (m.source.clone(), m.found.expect("found"))).collect();
    let mut sources: Vec<&str> = found.iter().map(|e| e.source.as_str()).collect();
    sources.sort();
    sources.dedup();
    for source in sources {
        for n in negatives {
            let first = spurious.iter().filter(|(s, f)| s == source && on(*f, n)).map(|(_, f)| *f).min();
            out.push(Match {
                event: n.event.clone(),
                source: source.into(),
                reference: reference.into(),
                found: first,
                truth: Some((n.start, n.end)),
                observed: true,
                negative: Some(n.event.clone()),
            });
        }
    }
}

/// The share of a reference event its source must have observed for the event to be scored.
pub const SEEN_SHARE: f64 = 0.75;

/// How long the source must have observed on either side of a reference event's start and end
/// (ns) for the event to be scored: where the data stop right after an end, no rule can tell
/// the end there from one later.
pub const EDGE_NS: i64 = 300_000_000;

/// The matches of the reference events that are events (not negatives).
fn match_positives(
    found: &[Ev],
    truth: &[Ev],
    reference: &str,
    observed: &BTreeMap<String, Vec<(i64, i64)>>,
) -> Vec<Match> {
    // (source, type) -> (found spans, reference spans).
    type Spans = Vec<(i64, i64)>;
    let mut groups: BTreeMap<(&str, &str), (Spans, Spans)> = BTreeMap::new();
    let sources: Vec<&str> = {
        let mut s: Vec<&str> =
            found.iter().map(|e| e.source.as_str()).chain(observed.keys().map(|k| k.as_str())).collect();
        s.sort();
        s.dedup();
        s
    };
    // Whether `source` saw the start and the end of a reference event (with [`EDGE_NS`] of data
    // around each), and at least [`SEEN_SHARE`] of it (a dropout over a hard brake's braking
    // hides the brake).
    let seen = |source: &str, (a, b): (i64, i64)| {
        let spans = observed.get(source).map_or(&[][..], |v| v.as_slice());
        let at = |t: i64| spans.iter().any(|s| s.0 <= t - EDGE_NS && t + EDGE_NS <= s.1);
        let covered: i64 = spans.iter().map(|s| (s.1.min(b) - s.0.max(a)).max(0)).sum();
        at(a) && at(b) && covered as f64 >= SEEN_SHARE * (b - a) as f64
    };
    for f in found {
        groups.entry((&f.source, &f.event)).or_default().0.push((f.start, f.end));
    }
    for t in truth {
        for s in &sources {
            groups.entry((s, &t.event)).or_default().1.push((t.start, t.end));
        }
    }
    let mut out = Vec::new();
    for ((source, event), (f, t)) in groups {
        let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
        for (i, a) in f.iter().enumerate() {
            for (j, b) in t.iter().enumerate() {
                if a.0 <= b.1 && b.0 <= a.1 {
                    pairs.push((iou(*a, *b), i, j));
                }
            }
        }
        pairs.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)).then(x.2.cmp(&y.2)));
        let (mut fu, mut tu) = (vec![false; f.len()], vec![false; t.len()]);
        let row = |found, truth: Option<(i64, i64)>| Match {
            event: event.into(),
            source: source.into(),
            reference: reference.into(),
            found,
            truth,
            observed: truth.is_none_or(|t| seen(source, t)),
            negative: None,
        };
        for (_, i, j) in pairs {
            if !fu[i] && !tu[j] {
                (fu[i], tu[j]) = (true, true);
                out.push(row(Some(f[i]), Some(t[j])));
            }
        }
        // A found event without a match where the reference has an event of any type that the
        // source could not see whole (its data end in the middle of a stop) cannot be judged.
        let unseen =
            |a: &(i64, i64)| truth.iter().any(|t| a.0 <= t.end && t.start <= a.1 && !seen(source, (t.start, t.end)));
        out.extend(
            f.iter().zip(&fu).filter(|(_, u)| !**u).map(|(a, _)| Match { observed: !unseen(a), ..row(Some(*a), None) }),
        );
        out.extend(t.iter().zip(&tu).filter(|(_, u)| !**u).map(|(b, _)| row(None, Some(*b))));
    }
    out
}

/// The matches as a batch of the matches table.
pub fn matches_batch(rows: &[Match], tolerance_ns: i64) -> RecordBatch {
    let ts = |f: &dyn Fn(&Match) -> Option<i64>| -> ArrayRef {
        Arc::new(rows.iter().map(f).collect::<TimestampNanosecondArray>().with_timezone("UTC"))
    };
    let err = |f: &dyn Fn((i64, i64)) -> i64| -> ArrayRef {
        Arc::new(rows.iter().map(|m| Some((f(m.found?) - f(m.truth?)) as f64 / 1e9)).collect::<Float64Array>())
    };
    let on_time = |m: &Match| {
        let (a, b) = (m.found?, m.truth?);
        Some((a.0 - b.0).abs() <= tolerance_ns && (a.1 - b.1).abs() <= tolerance_ns)
    };
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(rows.iter().map(|m| &m.event))),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|m| &m.source))),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|m| &m.reference))),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|m| m.outcome()))),
        ts(&|m| m.found.map(|f| f.0)),
        ts(&|m| m.found.map(|f| f.1)),
        ts(&|m| m.truth.map(|f| f.0)),
        ts(&|m| m.truth.map(|f| f.1)),
        err(&|x| x.0),
        err(&|x| x.1),
        Arc::new(rows.iter().map(|m| Some(iou(m.found?, m.truth?))).collect::<Float64Array>()),
        Arc::new(rows.iter().map(on_time).collect::<BooleanArray>()),
        Arc::new(rows.iter().map(|m| m.negative.as_deref()).collect::<StringArray>()),
    ];
    RecordBatch::try_new(event_matches_schema(), cols).expect("matches schema")
}

#[derive(Default)]
struct Sides {
    found: Vec<Ev>,
    truth: Vec<Ev>,
    observed: BTreeMap<String, Vec<(i64, i64)>>,
}

struct EvalOp {
    tolerance_ns: i64,
    drives: HashMap<u64, Sides>,
}

impl Operator for EvalOp {
    fn on_batch(&mut self, drive: &DriveCtx, input: usize, batch: &RecordBatch, _out: &mut Out) {
        let d = self.drives.entry(drive.seq).or_default();
        match input {
            0 => d.found.extend(events_of(batch)),
            1 => d.truth.extend(events_of(batch)),
            _ => {
                let source = batch.column(0).as_string::<i32>();
                let (a, b) = (batch.column(1), batch.column(2));
                let (a, b) = (a.as_primitive::<TimestampNanosecondType>(), b.as_primitive::<TimestampNanosecondType>());
                for i in 0..batch.num_rows() {
                    d.observed.entry(source.value(i).to_string()).or_default().push((a.value(i), b.value(i)));
                }
            }
        }
    }

    fn on_drive_end(&mut self, drive: &DriveCtx, out: &mut Out) {
        let d = self.drives.remove(&drive.seq).unwrap_or_default();
        let rows = match_events(&d.found, &d.truth, &d.observed);
        if !rows.is_empty() {
            out.batch(0, matches_batch(&rows, self.tolerance_ns));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev(event: &str, source: &str, start: i64, end: i64) -> Ev {
        Ev { event: event.into(), source: source.into(), start, end, negative: false }
    }

    #[test]
    fn events_match_one_to_one_by_overlap() {
        let s = 1_000_000_000;
        let truth = [
            ev("stop", "script", 10 * s, 20 * s),
            ev("stop", "script", 30 * s, 40 * s),
            ev("left_turn", "script", 50 * s, 60 * s),
        ];
        let found = [
            ev("stop", "m", 11 * s, 21 * s),
            ev("stop", "m", 12 * s, 18 * s), // a second, worse match of the first stop: spurious
            ev("right_turn", "m", 50 * s, 60 * s),
        ];
        let observed = BTreeMap::from([("m".to_string(), vec![(0, 45 * s)])]);
        let rows = match_events(&found, &truth, &observed);
        let outcomes: Vec<(&str, &str)> = rows.iter().map(|m| (m.event.as_str(), m.outcome())).collect();
        // The left turn at 50..60 was not observed (the source's data end at 45), so neither it
        // nor the right turn found over it is scored.
        assert_eq!(
            outcomes,
            [
                ("stop", "hit"),
                ("stop", "spurious"),
                ("stop", "missed"),
                ("left_turn", "unobserved"),
                ("right_turn", "unobserved")
            ]
        );
        let b = matches_batch(&rows, s);
        let start_err = b.column_by_name("start_error_s").unwrap().as_primitive::<arrow::datatypes::Float64Type>();
        assert_eq!(start_err.value(0), 1.0);
        assert!(b.column_by_name("within_tolerance").unwrap().as_boolean().value(0));
        assert!(b.column_by_name("iou").unwrap().is_null(1));
    }

    #[test]
    fn negatives_count_the_false_alarms_on_them_and_a_mostly_unseen_event_is_not_scored() {
        let s = 1_000_000_000;
        let neg = |e: &str, a: i64, b: i64| Ev { negative: true, ..ev(e, "script", a * s, b * s) };
        let truth = [
            ev("stop", "script", 10 * s, 30 * s),
            neg("creep", 15, 18),
            neg("s_bend", 40, 50),
            neg("parking", 60, 70),
            // Seen at its start and end, but a gap over 20 % of it.
            ev("hard_brake", "script", 80 * s, 90 * s),
        ];
        // The stop overlaps the creep (no false alarm: it is in the reference); a start on
        // the creep and a lane change on the S-bend are.
        let found = [
            ev("stop", "gt", 10 * s, 30 * s),
            ev("start", "gt", 16 * s, 17 * s),
            ev("lane_change_left", "gt", 42 * s, 45 * s),
        ];
        let observed = BTreeMap::from([("gt".to_string(), vec![(0, 83 * s), (86 * s, 100 * s)])]);
        let rows = match_events(&found, &truth, &observed);
        let by = |o: &str| {
            rows.iter()
                .filter(|m| m.outcome() == o)
                .map(|m| (m.event.as_str(), m.negative.as_deref()))
                .collect::<Vec<_>>()
        };
        assert_eq!(by("hit"), [("stop", None)]);
        assert_eq!(by("spurious"), [("start", Some("creep")), ("lane_change_left", Some("s_bend"))]);
        assert_eq!(
            by("negative"),
            [("creep", Some("creep")), ("s_bend", Some("s_bend")), ("parking", Some("parking"))]
        );
        let hit = |k: &str| rows.iter().find(|m| m.outcome() == "negative" && m.event == k).unwrap().found;
        assert_eq!(
            (hit("creep"), hit("s_bend"), hit("parking")),
            (Some((16 * s, 17 * s)), Some((42 * s, 45 * s)), None)
        );
        assert_eq!(by("unobserved"), [("hard_brake", None)], "70 % seen");
        let mut report = crate::sinks::event_report::Report::default();
        report.add(&matches_batch(&rows, s / 2));
        let md = report.markdown();
        assert!(md.contains("| creep | 1 | 1 | start 1 |"), "{md}");
        assert!(md.contains("| parking | 1 | 0 | – |"), "{md}");
        assert!(md.contains("| lane_change_left (not in the reference) | 0 | 1 |"), "{md}");
        assert!(!md.contains("| s_bend (not"), "negatives are not event types: {md}");
    }

    #[test]
    fn a_reference_file_becomes_an_events_table() {
        let tmp = tempfile::tempdir().unwrap();
        let schema = Arc::new(arrow::datatypes::Schema::new(vec![
            arrow::datatypes::Field::new("event", DataType::Utf8, false),
            arrow::datatypes::Field::new("start", crate::can::time_type(), false),
            arrow::datatypes::Field::new("end", crate::can::time_type(), false),
        ]));
        let b = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(StringArray::from(vec!["stop"])),
                Arc::new(TimestampNanosecondArray::from(vec![1_000_000_000]).with_timezone("UTC")),
                Arc::new(TimestampNanosecondArray::from(vec![3_500_000_000]).with_timezone("UTC")),
            ],
        )
        .unwrap();
        let path = tmp.path().join("events.parquet");
        let mut w = parquet::arrow::ArrowWriter::try_new(std::fs::File::create(&path).unwrap(), schema, None).unwrap();
        w.write(&b).unwrap();
        w.close().unwrap();
        let t = read_reference(&path, "script").unwrap();
        assert_eq!(events_of(&t), [ev("stop", "script", 1_000_000_000, 3_500_000_000)]);
        assert_eq!(t.column(3).as_primitive::<arrow::datatypes::Float64Type>().value(0), 2.5);
        assert!(read_reference(&tmp.path().join("none.parquet"), "s").is_err());
    }
}
