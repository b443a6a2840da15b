//! Driving events found by rules over a kinematics-like table: plain functions and types the
//! `events` stage runs (no timely, no configuration parsing).
//!
//! 1. [`Samples`]: a drive's rows (one source: the CAN ground truth, or one model's
//!    predictions), the signals the rules read, in any order.
//! 2. [`Resampler::segments`]: the signals on a regular grid of the CAN clock (default 10 Hz),
//!    numeric ones linear between their samples and booleans held, as the dataset builder takes
//!    labels ([`crate::domain::labels::Series`]), never across a gap: a signal whose samples are further
//!    apart than its threshold is null there, and where no row of any signal comes for longer
//!    than the segment gap the grid is cut into separate segments.
//! 3. [`RuleSet::detect`]: on each segment, the derived signals (expressions with window
//!    functions, [`crate::domain::expr`]) and then each rule's state machine: an event starts where the
//!    `enter` condition has held for `enter_for_s` (its start moved back over the instants just
//!    before where `start_while` holds), and ends at the first instant where `exit` holds
//!    (default: where `enter` no longer does). Events of a rule closer than its merge gap are
//!    joined; those that do not end where `ends_with` holds, shorter than the rule's minimum
//!    duration, or overlapping an event of a rule named in `unless` are dropped. An event still open where its segment ends (the drive's end, or
//!    a gap in the data) is closed there and marked `open_end`; one already under way where its
//!    segment starts is marked `open_start`.
//!
//! The whole drive is evaluated at its end, so an event crossing a batch, file or clip boundary
//! is found whole; only the signals the rules read are kept until then (a few numbers per row).

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, BooleanArray, Float64Array, RecordBatch, TimestampNanosecondArray};
use arrow::datatypes::{DataType, Field, Float64Type, Schema, SchemaRef};

use crate::domain::expr::{Expr, Ty};
use crate::domain::labels::Series;

/// A signal the rules read from the input: its column and type; `only_while` names the signal
/// (by index) that must be true for it to exist (a lead car's distance only while a lead car is
/// present).
#[derive(Debug, Clone, PartialEq)]
pub struct Signal {
    /// Column name.
    pub name: String,
    /// Number or boolean.
    pub ty: Ty,
    /// Index of the boolean signal it exists under.
    pub only_while: Option<usize>,
}

/// One source's rows of a drive: times (ns, CAN clock) and the signals' values (booleans as
/// 0 / 1), and each row's clip (an index into `clip_names`) where the input has clips.
#[derive(Debug, Default, Clone)]
pub struct Samples {
    /// Row times.
    pub t: Vec<i64>,
    /// Per signal, per row.
    pub values: Vec<Vec<Option<f64>>>,
    /// Per row, the clip.
    pub clip: Vec<Option<u32>>,
}

impl Samples {
    /// Empty samples of `signals` signals.
    pub fn new(signals: usize) -> Self {
        Self { t: Vec::new(), values: vec![Vec::new(); signals], clip: Vec::new() }
    }

    /// Rows.
    pub fn len(&self) -> usize {
        self.t.len()
    }

    /// No rows.
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// Sorts the rows by time (stable: rows of one time keep their order).
    pub fn sort(&mut self) {
        if self.t.windows(2).all(|w| w[0] <= w[1]) {
            return;
        }
        let mut order: Vec<usize> = (0..self.t.len()).collect();
        order.sort_by_key(|&i| self.t[i]);
        self.t = order.iter().map(|&i| self.t[i]).collect();
        for v in &mut self.values {
            *v = order.iter().map(|&i| v[i]).collect();
        }
        if !self.clip.is_empty() {
            self.clip = order.iter().map(|&i| self.clip[i]).collect();
        }
    }

    /// The distinct clips of the rows from `start` to `end` (ns, inclusive), in time order.
    pub fn clips_between(&self, start: i64, end: i64) -> Vec<u32> {
        let (a, b) = (self.t.partition_point(|&t| t < start), self.t.partition_point(|&t| t <= end));
        let mut out: Vec<u32> = Vec::new();
        for c in self.clip.get(a..b).unwrap_or_default().iter().flatten() {
            if !out.contains(c) {
                out.push(*c);
            }
        }
        out
    }
}

/// How signals are put on the grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Resampler {
    /// Grid period, ns.
    pub period_ns: i64,
    /// A signal is null where its samples are further apart than this many of its mean periods
    /// (as the dataset builder's labels)...
    pub gap_periods: f64,
    /// ...or than this, ns, where given.
    pub max_gap_ns: Option<i64>,
    /// No row of any signal for longer than this (ns) cuts the grid into segments.
    pub segment_gap_ns: i64,
}

/// A stretch of the grid without a gap in the data: one batch, `time` and then the signals.
#[derive(Debug, Clone)]
pub struct Segment {
    /// The grid instants, ns.
    pub times: Vec<i64>,
    /// `time` and the signals on those instants.
    pub batch: RecordBatch,
}

impl Resampler {
    /// The schema of a segment's batch.
    pub fn schema(signals: &[Signal]) -> SchemaRef {
        let mut f = vec![Field::new("time", crate::can::time_type(), false)];
        for s in signals {
            let dt = if s.ty == Ty::Bool { DataType::Boolean } else { DataType::Float64 };
            f.push(Field::new(&s.name, dt, true));
        }
        Arc::new(Schema::new(f))
    }

    /// The grid segments of `samples` (sorted).
    pub fn segments(&self, samples: &Samples, signals: &[Signal]) -> Vec<Segment> {
        let series: Vec<Series> = signals
            .iter()
            .enumerate()
            .map(|(k, s)| {
                let mut out = Series::default();
                for (i, v) in samples.values[k].iter().enumerate() {
                    // A row that says the condition is false is a sample of the signals that
                    // exist only under it: they are absent (NaN) there.
                    let absent = s.only_while.is_some_and(|w| samples.values[w][i] == Some(0.0));
                    if let Some(v) = if absent { Some(f64::NAN) } else { *v } {
                        out.t.push(samples.t[i]);
                        out.v.push(v);
                    }
                }
                out.with_gap(self.max_gap_ns, self.gap_periods)
            })
            .collect();
        let mut rows = samples.t.clone();
        rows.dedup();
        let rows = Series { v: vec![0.0; rows.len()], t: rows, max_gap_ns: self.segment_gap_ns };
        let schema = Self::schema(signals);
        let p = self.period_ns;
        rows.spans()
            .into_iter()
            .filter_map(|(a, b)| {
                let first = a.div_euclid(p) * p + if a.rem_euclid(p) == 0 { 0 } else { p };
                let times: Vec<i64> = (0..).map(|k| first + k * p).take_while(|&t| t <= b).collect();
                (!times.is_empty()).then(|| self.segment(times, &series, signals, schema.clone()))
            })
            .collect()
    }

    fn segment(&self, times: Vec<i64>, series: &[Series], signals: &[Signal], schema: SchemaRef) -> Segment {
        let held = |k: usize, t: i64| series[k].hold(t).value;
        let mut cols: Vec<ArrayRef> =
            vec![Arc::new(TimestampNanosecondArray::from(times.clone()).with_timezone("UTC"))];
        for (k, s) in signals.iter().enumerate() {
            cols.push(match s.ty {
                Ty::Bool => Arc::new(times.iter().map(|&t| held(k, t).map(|v| v > 0.5)).collect::<BooleanArray>()),
                Ty::Number => Arc::new(
                    times
                        .iter()
                        .map(|&t| {
                            let exists = s.only_while.is_none_or(|w| held(w, t).is_some_and(|v| v > 0.5));
                            series[k].linear(t).value.filter(|_| exists)
                        })
                        .collect::<Float64Array>(),
                ),
            });
        }
        Segment { times, batch: RecordBatch::try_new(schema, cols).expect("segment schema") }
    }
}

impl Segment {
    /// The spans (ns, first and last instant) where every signal is known: a value, or for a
    /// signal that exists only under another one, that one known to be false. Where a signal
    /// is null, an event's start or end cannot be seen.
    pub fn observed(&self, signals: &[Signal]) -> Vec<(i64, i64)> {
        let b = &self.batch;
        let known = |i: usize| {
            signals.iter().enumerate().all(|(k, s)| {
                b.column(k + 1).is_valid(i)
                    || s.only_while.is_some_and(|w| {
                        let p = b.column(w + 1).as_boolean();
                        p.is_valid(i) && !p.value(i)
                    })
            })
        };
        let mut out: Vec<(i64, i64)> = Vec::new();
        let mut open = false;
        for (i, &t) in self.times.iter().enumerate() {
            match (known(i), open) {
                (true, true) => out.last_mut().expect("open span").1 = t,
                (true, false) => out.push((t, t)),
                _ => {}
            }
            open = known(i);
        }
        out
    }
}

/// Which value of the peak signal over an event is its peak.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum PeakBy {
    /// The largest.
    #[default]
    Max,
    /// The smallest (a left turn's heading change).
    Min,
    /// The largest in magnitude, with its sign.
    Abs,
}

/// A compiled rule.
#[derive(Debug, Clone)]
pub struct Rule {
    /// The event type it finds.
    pub event: String,
    /// The condition that starts an event.
    pub enter: Expr,
    /// The condition that ends it (default: `enter` no longer holds).
    pub exit: Option<Expr>,
    /// An event's start moves back over the instants just before it where this holds.
    pub start_while: Option<Expr>,
    /// An event is kept only where this holds at the instant it ends (the lead car lost at the
    /// end of a disappearance).
    pub ends_with: Option<Expr>,
    /// `enter` must hold this long (s) before an event starts.
    pub enter_for_s: f64,
    /// Events shorter than this (s) are dropped.
    pub min_duration_s: f64,
    /// Events closer than this (s) are joined.
    pub merge_gap_s: f64,
    /// The rule's main signal, whose peak over the event is reported.
    pub peak: Option<Expr>,
    /// Which value is the peak.
    pub peak_by: PeakBy,
    /// Events overlapping an event of these rules (by event type) are dropped.
    pub unless: Vec<String>,
    /// A condition over the event's instants ([`crate::domain::expr::compile_over_events`]): events
    /// where it is false are dropped (where a gap leaves it unknown, kept).
    pub keep_if: Option<Expr>,
    /// A number over the event's instants: how well the event explains the signals, which
    /// decides between overlapping events of an exclusive group.
    pub score: Option<Expr>,
}

/// Event types that cannot hold at once: where events of two of them overlap, the one with the
/// higher score stays and the others are dropped (and counted on it).
#[derive(Debug, Clone, PartialEq)]
pub struct Exclusive {
    /// The group's name.
    pub name: String,
    /// Its event types.
    pub events: Vec<String>,
}

/// A found event.
#[derive(Debug, Clone, PartialEq)]
pub struct Found {
    /// Index of its rule.
    pub rule: usize,
    /// Start, ns.
    pub start: i64,
    /// End, ns.
    pub end: i64,
    /// Peak of the rule's main signal.
    pub peak: Option<f64>,
    /// Under way where the data start.
    pub open_start: bool,
    /// Still under way where the data end (closed there).
    pub open_end: bool,
    /// The rule's score of it.
    pub score: Option<f64>,
    /// The events of its exclusive groups it overlapped and won over: their rule and score.
    pub suppressed: Vec<(usize, Option<f64>)>,
}

/// Derived signals and rules, evaluated on a grid.
#[derive(Debug, Clone)]
pub struct RuleSet {
    /// Derived signals, in order (each may use the earlier ones).
    pub derive: Vec<(String, Expr)>,
    /// The rules.
    pub rules: Vec<Rule>,
    /// Groups of event types that exclude each other.
    pub exclusive: Vec<Exclusive>,
    /// Grid period, s.
    pub period_s: f64,
}

/// An event on a segment: instants `start..end` (`end` the first outside, or the segment's
/// length).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Span {
    start: usize,
    end: usize,
}

impl RuleSet {
    /// The events of every rule over a drive's segments: each rule's events, then the
    /// exclusive groups decided, then `unless`.
    pub fn detect(&self, segments: &[Segment]) -> Result<Vec<Found>, String> {
        let mut found = Vec::new();
        for seg in segments {
            let batch = self.with_derived(&seg.batch)?;
            for (r, rule) in self.rules.iter().enumerate() {
                found.extend(self.rule_on(r, rule, &batch, &seg.times)?);
            }
        }
        Ok(self.apply_unless(self.apply_exclusive(found)))
    }

    /// Whether events of rule `a` exclude events of rule `b`, for every pair of rules: both in one
    /// exclusive group (a rule never excludes itself).
    fn exclusions(&self) -> Vec<Vec<bool>> {
        let n = self.rules.len();
        let in_group = |g: &Exclusive, r: usize| g.events.contains(&self.rules[r].event);
        (0..n)
            .map(|a| {
                (0..n).map(|b| a != b && self.exclusive.iter().any(|g| in_group(g, a) && in_group(g, b))).collect()
            })
            .collect()
    }

    /// Decides the exclusive groups: the events of their rules in order of score (the higher
    /// first; an event without a score after those with one; then the longer, the earlier, the
    /// rule declared first), each kept unless it overlaps a kept event it excludes, which then
    /// counts it as suppressed.
    fn apply_exclusive(&self, mut found: Vec<Found>) -> Vec<Found> {
        let excludes = self.exclusions();
        let grouped = |f: &Found| excludes[f.rule].iter().any(|&x| x);
        let mut order: Vec<usize> = (0..found.len()).filter(|&i| grouped(&found[i])).collect();
        order.sort_by(|&i, &j| {
            let (a, b) = (&found[i], &found[j]);
            let score = |f: &Found| f.score.filter(|s| !s.is_nan());
            match (score(a), score(b)) {
                (Some(x), Some(y)) => y.total_cmp(&x),
                (x, y) => y.is_some().cmp(&x.is_some()),
            }
            .then((b.end - b.start).cmp(&(a.end - a.start)))
            .then(a.start.cmp(&b.start))
            .then(a.rule.cmp(&b.rule))
        });
        let mut kept: Vec<usize> = Vec::new();
        let mut dropped = vec![false; found.len()];
        for i in order {
            let f = &found[i];
            let winner = kept.iter().copied().find(|&k| {
                let g = &found[k];
                excludes[g.rule][f.rule] && g.start < f.end && f.start < g.end
            });
            match winner {
                Some(k) => {
                    let lost = (f.rule, f.score);
                    found[k].suppressed.push(lost);
                    dropped[i] = true;
                }
                None => kept.push(i),
            }
        }
        found.into_iter().zip(dropped).filter_map(|(f, d)| (!d).then_some(f)).collect()
    }

    /// The segment with the derived signals appended.
    fn with_derived(&self, batch: &RecordBatch) -> Result<RecordBatch, String> {
        let mut batch = batch.clone();
        for (name, e) in &self.derive {
            let col = e.eval_on_grid(&batch, self.period_s).map_err(|m| format!("derived signal `{name}`: {m}"))?;
            let mut fields: Vec<Field> = batch.schema().fields().iter().map(|f| f.as_ref().clone()).collect();
            fields.push(Field::new(name, col.data_type().clone(), true));
            let mut cols = batch.columns().to_vec();
            cols.push(col);
            batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).map_err(|e| e.to_string())?;
        }
        Ok(batch)
    }

    fn rule_on(&self, r: usize, rule: &Rule, batch: &RecordBatch, times: &[i64]) -> Result<Vec<Found>, String> {
        let cond = |e: &Expr| -> Result<Vec<Option<bool>>, String> {
            let a = e.eval_on_grid(batch, self.period_s).map_err(|m| format!("rule `{}`: {m}", rule.event))?;
            let b = a.as_boolean();
            Ok((0..b.len()).map(|i| b.is_valid(i).then(|| b.value(i))).collect())
        };
        let enter = cond(&rule.enter)?;
        let exit = match &rule.exit {
            Some(e) => cond(e)?,
            None => enter.iter().map(|x| x.map(|v| !v)).collect(),
        };
        let back = match &rule.start_while {
            Some(e) => cond(e)?,
            None => vec![Some(false); enter.len()],
        };
        let need = ((rule.enter_for_s / self.period_s - 1e-9).ceil() as usize).max(1);
        let mut spans = merge_spans(machine(&enter, &exit, &back, need), times, rule.merge_gap_s);
        if let Some(e) = &rule.ends_with {
            let at_end = cond(e)?;
            spans.retain(|s| at_end.get(s.end).copied().flatten() == Some(true));
        }
        let peak = match &rule.peak {
            Some(e) => {
                let a =
                    e.eval_on_grid(batch, self.period_s).map_err(|m| format!("rule `{}`: peak: {m}", rule.event))?;
                Some(a.as_primitive::<Float64Type>().clone())
            }
            None => None,
        };
        let n = times.len();
        let last = |s: &Span| s.end.min(n - 1).max(s.start);
        spans.retain(|s| (times[last(s)] - times[s.start]) as f64 / 1e9 + 1e-9 >= rule.min_duration_s);
        let over = |e: &Expr, spans: &[Span]| {
            let at: Vec<(usize, usize)> = spans.iter().map(|s| (s.start, last(s))).collect();
            e.eval_over_spans(batch, self.period_s, &at).map_err(|m| format!("rule `{}`: {m}", rule.event))
        };
        if let Some(e) = &rule.keep_if {
            // Dropped where it is false; where a gap in the data leaves it unknown (null), kept,
            // as a null neither starts nor ends an event.
            let keep = over(e, &spans)?;
            let keep = keep.as_boolean();
            let mut i = 0;
            spans.retain(|_| {
                i += 1;
                keep.is_null(i - 1) || keep.value(i - 1)
            });
        }
        let score = match &rule.score {
            Some(e) => Some(over(e, &spans)?.as_primitive::<Float64Type>().clone()),
            None => None,
        };
        Ok(spans
            .iter()
            .enumerate()
            .map(|(k, s)| Found {
                rule: r,
                start: times[s.start],
                end: times[last(s)],
                peak: peak.as_ref().and_then(|p| peak_of(p, s.start, last(s), rule.peak_by)),
                open_start: s.start == 0,
                open_end: s.end >= n,
                score: score.as_ref().and_then(|a| a.is_valid(k).then(|| a.value(k))),
                suppressed: Vec::new(),
            })
            .collect())
    }

    /// Drops the events that overlap an event of a rule their rule names in `unless`.
    fn apply_unless(&self, found: Vec<Found>) -> Vec<Found> {
        let keep: Vec<bool> = found
            .iter()
            .map(|f| {
                let unless = &self.rules[f.rule].unless;
                !found
                    .iter()
                    .any(|g| unless.contains(&self.rules[g.rule].event) && g.start <= f.end && f.start <= g.end)
            })
            .collect();
        found.into_iter().zip(keep).filter_map(|(f, k)| k.then_some(f)).collect()
    }
}

/// The rule state machine over a segment's instants: `enter` held for `need` instants starts an
/// event (at the first of them, moved back while `back` holds, never into the previous event);
/// the first instant where `exit` holds ends it. Nulls neither start nor end one, nor break a
/// run of `enter` (they count in its length), and the move back goes on across nulls to where
/// `back` held before them.
fn machine(enter: &[Option<bool>], exit: &[Option<bool>], back: &[Option<bool>], need: usize) -> Vec<Span> {
    let mut out = Vec::new();
    let (mut run, mut active, mut floor) = (None::<usize>, None::<usize>, 0usize);
    for i in 0..enter.len() {
        match active {
            None if enter[i] == Some(true) => {
                let first = *run.get_or_insert(i);
                if i + 1 - first >= need {
                    let mut start = first;
                    while start > floor && back[start - 1] != Some(false) {
                        start -= 1;
                    }
                    // Not onto the nulls it crossed last.
                    while start < first && back[start].is_none() {
                        start += 1;
                    }
                    active = Some(start);
                }
            }
            // A null neither starts nor breaks a run (a logger dropout while at rest).
            None if enter[i].is_none() => {}
            None => run = None,
            Some(start) if exit[i] == Some(true) => {
                out.push(Span { start, end: i });
                (active, run, floor) = (None, None, i);
            }
            Some(_) => {}
        }
    }
    if let Some(start) = active {
        out.push(Span { start, end: enter.len() });
    }
    out
}

/// Joins spans whose gap (from one's end to the next's start) is at most `gap_s`.
fn merge_spans(spans: Vec<Span>, times: &[i64], gap_s: f64) -> Vec<Span> {
    let gap_ns = (gap_s * 1e9).round() as i64;
    let at = |i: usize| times[i.min(times.len() - 1)];
    let mut out: Vec<Span> = Vec::new();
    for s in spans {
        match out.last_mut() {
            Some(last) if gap_ns > 0 && at(s.start) - at(last.end) <= gap_ns => last.end = s.end,
            _ => out.push(s),
        }
    }
    out
}

/// The peak of `values` over instants `a..=b`.
fn peak_of(values: &Float64Array, a: usize, b: usize, by: PeakBy) -> Option<f64> {
    let it = (a..=b).filter(|&i| values.is_valid(i)).map(|i| values.value(i));
    match by {
        PeakBy::Max => it.reduce(f64::max),
        PeakBy::Min => it.reduce(f64::min),
        PeakBy::Abs => it.reduce(|x, y| if y.abs() > x.abs() { y } else { x }),
    }
}

/// A stable hex digest of a text (64-bit FNV-1a): the rule set's hash in the events table.
pub fn digest(text: &str) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn b(x: &[i32]) -> Vec<Option<bool>> {
        x.iter().map(|&v| if v < 0 { None } else { Some(v == 1) }).collect()
    }

    fn spans(v: &[Span]) -> Vec<(usize, usize)> {
        v.iter().map(|s| (s.start, s.end)).collect()
    }

    #[test]
    fn the_machine_has_hysteresis_a_hold_time_and_extends_back() {
        let enter = b(&[0, 1, 1, 0, 0, 1, 1, 1, 0, 0]);
        let exit_ = b(&[0, 0, 0, 0, 1, 0, 0, 0, 0, 1]);
        let none = vec![Some(false); 10];
        // Ends where exit holds, not where enter stops.
        assert_eq!(spans(&machine(&enter, &exit_, &none, 1)), [(1, 4), (5, 9)]);
        // Enter must hold three instants: only the second run does, from its first instant.
        assert_eq!(spans(&machine(&enter, &exit_, &none, 3)), [(5, 9)]);
        // Moved back over the instants before where `back` holds, not into the last event.
        let back = b(&[0, 0, 0, 1, 1, 1, 0, 0, 0, 0]);
        assert_eq!(spans(&machine(&enter, &exit_, &back, 3)), [(3, 9)]);
        assert_eq!(spans(&machine(&enter, &exit_, &back, 1)), [(1, 4), (4, 9)]);
        // Still open at the end; nulls neither start nor end an event.
        let enter = b(&[-1, 1, -1, 0]);
        assert_eq!(spans(&machine(&enter, &b(&[-1, -1, -1, -1]), &[Some(false); 4], 1)), [(1, 4)]);
        // Nor break a run: enter held over three instants with a null between.
        let enter = b(&[0, 1, -1, 1, 0]);
        assert_eq!(spans(&machine(&enter, &b(&[0, 0, 0, 0, 1]), &[Some(false); 5], 3)), [(1, 4)]);
        assert_eq!(spans(&machine(&b(&[0, 1, 0, 1, 0]), &b(&[0, 0, 0, 0, 1]), &[Some(false); 5], 2)), []);
        // The move back crosses unknown instants to where `back` held, and no further.
        let (enter, never) = (b(&[0, 0, 0, 0, 1, 0]), b(&[0; 6]));
        assert_eq!(spans(&machine(&enter, &never, &b(&[0, 1, -1, -1, 0, 0]), 1)), [(1, 6)]);
        assert_eq!(spans(&machine(&enter, &never, &b(&[-1, 0, -1, -1, 0, 0]), 1)), [(4, 6)]);
    }

    #[test]
    fn close_spans_merge() {
        let t: Vec<i64> = (0..10).map(|i| i * 100_000_000).collect();
        let s = vec![Span { start: 1, end: 3 }, Span { start: 5, end: 6 }, Span { start: 9, end: 10 }];
        assert_eq!(spans(&merge_spans(s.clone(), &t, 0.2)), [(1, 6), (9, 10)]);
        assert_eq!(spans(&merge_spans(s, &t, 0.0)), [(1, 3), (5, 6), (9, 10)]);
    }

    fn stop_rules() -> RuleSet {
        let cols = |n: &str| match n {
            "speed_kmh" | "accel" => Some(Ty::Number),
            _ => None,
        };
        let known = ["speed_kmh", "accel"];
        let c = |t: &str| crate::domain::expr::compile(t, &cols, &known).unwrap();
        RuleSet {
            derive: vec![("accel".into(), c("derivative(speed_kmh) / 3.6"))],
            rules: vec![Rule {
                event: "stop".into(),
                enter: c("speed_kmh < 1"),
                exit: Some(c("speed_kmh > 1 AND accel < 0.2")),
                start_while: Some(c("accel < -0.2")),
                ends_with: None,
                enter_for_s: 0.5,
                min_duration_s: 0.0,
                merge_gap_s: 0.0,
                peak: Some(c("speed_kmh")),
                peak_by: PeakBy::Min,
                unless: vec![],
                keep_if: None,
                score: None,
            }],
            exclusive: vec![],
            period_s: 0.1,
        }
    }

    #[test]
    fn a_stop_is_found_from_braking_to_cruising_on_the_grid() {
        // 20 Hz samples: 36 km/h, braking at 2 m/s^2 from 1 s, 5 s at rest, then 2 m/s^2 back.
        let mut s = Samples::new(1);
        for i in 0..400 {
            let t = i as f64 * 0.05;
            let v = match t {
                t if t < 1.0 => 10.0,
                t if t < 6.0 => 10.0 - 2.0 * (t - 1.0),
                t if t < 11.0 => 0.0,
                t if t < 16.0 => 2.0 * (t - 11.0),
                _ => 10.0,
            };
            s.t.push(1_000_000_000_000 + i * 50_000_000);
            s.values[0].push(Some(v * 3.6));
        }
        let signals = [Signal { name: "speed_kmh".into(), ty: Ty::Number, only_while: None }];
        let r = Resampler { period_ns: 100_000_000, gap_periods: 5.0, max_gap_ns: None, segment_gap_ns: 1_000_000_000 };
        let segs = r.segments(&s, &signals);
        assert_eq!(segs.len(), 1);
        assert_eq!(segs[0].times.len(), 200);
        let found = stop_rules().detect(&segs).unwrap();
        assert_eq!(found.len(), 1, "{found:?}");
        let f = &found[0];
        let at = |ns: i64| (ns - 1_000_000_000_000) as f64 / 1e9;
        assert!((at(f.start) - 1.0).abs() <= 0.1, "start {}", at(f.start));
        // The central difference sees the end of the acceleration one instant late.
        assert!((at(f.end) - 16.0).abs() <= 0.15, "end {}", at(f.end));
        assert_eq!(f.peak, Some(0.0));
        assert!(!f.open_start && !f.open_end);
    }

    #[test]
    fn a_gap_cuts_the_grid_and_an_open_event_is_marked() {
        let mut s = Samples::new(1);
        // Standing still throughout, with 3 s without rows in the middle.
        for i in (0..40).chain(70..100) {
            s.t.push(i * 100_000_000);
            s.values[0].push(Some(0.0));
        }
        let signals = [Signal { name: "speed_kmh".into(), ty: Ty::Number, only_while: None }];
        let r = Resampler { period_ns: 100_000_000, gap_periods: 5.0, max_gap_ns: None, segment_gap_ns: 1_000_000_000 };
        let segs = r.segments(&s, &signals);
        assert_eq!(segs.len(), 2);
        let found = stop_rules().detect(&segs).unwrap();
        assert_eq!(found.len(), 2);
        assert!(found.iter().all(|f| f.open_start && f.open_end), "{found:?}");
        assert_eq!((found[0].start, found[0].end), (0, 3_900_000_000));
        assert_eq!(segs[0].observed(&signals), [(0, 3_900_000_000)]);
    }

    #[test]
    fn lead_signals_exist_only_with_a_lead_car_and_booleans_are_held() {
        let mut s = Samples::new(2);
        for (i, (p, d)) in [(1.0, 30.0), (1.0, 20.0), (0.0, f64::NAN), (0.0, f64::NAN)].iter().enumerate() {
            s.t.push(i as i64 * 200_000_000);
            s.values[0].push(Some(*p));
            s.values[1].push(if d.is_nan() { None } else { Some(*d) });
        }
        let signals = [
            Signal { name: "lead_present".into(), ty: Ty::Bool, only_while: None },
            Signal { name: "lead_distance_m".into(), ty: Ty::Number, only_while: Some(0) },
        ];
        let r = Resampler { period_ns: 100_000_000, gap_periods: 5.0, max_gap_ns: None, segment_gap_ns: 1_000_000_000 };
        let seg = &r.segments(&s, &signals)[0];
        let lead = seg.batch.column(1).as_boolean();
        let dist = seg.batch.column(2).as_primitive::<Float64Type>();
        assert_eq!(lead.iter().collect::<Vec<_>>(), [true, true, true, true, false, false, false].map(Some));
        assert_eq!(dist.iter().collect::<Vec<_>>()[..5], [Some(30.0), Some(25.0), Some(20.0), Some(20.0), None]);
    }

    #[test]
    fn clips_of_a_span_are_distinct_and_in_order() {
        let s = Samples { t: vec![0, 10, 20, 30], values: vec![], clip: vec![Some(1), Some(1), None, Some(0)] };
        assert_eq!(s.clips_between(5, 30), [1, 0]);
        assert_eq!(digest("abc"), digest("abc"));
        assert_ne!(digest("abc"), digest("abd"));
    }

    /// A rule set over one signal `yaw` (deg/s) with `rules` as (event, enter, keep_if, score)
    /// and one exclusive group of all of them.
    fn yaw_rules(rules: &[(&str, &str, Option<&str>, &str)]) -> RuleSet {
        let cols = |n: &str| (n == "yaw").then_some(Ty::Number);
        let c = |t: &str| crate::domain::expr::compile(t, &cols, &["yaw"]).unwrap();
        let over = |t: &str| crate::domain::expr::compile_over_events(t, &cols, &["yaw"]).unwrap();
        RuleSet {
            derive: vec![],
            rules: rules
                .iter()
                .map(|(event, enter, keep, score)| Rule {
                    event: event.to_string(),
                    enter: c(enter),
                    exit: None,
                    start_while: None,
                    ends_with: None,
                    enter_for_s: 0.0,
                    min_duration_s: 0.0,
                    merge_gap_s: 0.0,
                    peak: Some(c("yaw")),
                    peak_by: PeakBy::Abs,
                    unless: vec![],
                    keep_if: keep.map(over),
                    score: Some(over(score)),
                })
                .collect(),
            exclusive: vec![Exclusive { name: "heading".into(), events: rules.iter().map(|r| r.0.into()).collect() }],
            period_s: 0.1,
        }
    }

    fn yaw_segment(yaw: &[f64]) -> Vec<Segment> {
        let mut s = Samples::new(1);
        for (i, y) in yaw.iter().enumerate() {
            s.t.push(i as i64 * 100_000_000);
            s.values[0].push(Some(*y));
        }
        let signals = [Signal { name: "yaw".into(), ty: Ty::Number, only_while: None }];
        let r = Resampler { period_ns: 100_000_000, gap_periods: 5.0, max_gap_ns: None, segment_gap_ns: 1_000_000_000 };
        r.segments(&s, &signals)
    }

    #[test]
    fn overlapping_events_of_an_exclusive_group_leave_the_best_scored_one() {
        // Left 2 s at -10 deg/s (20 degrees), right 1 s at +10 (10 degrees), then left 1 s again.
        let yaw: Vec<f64> = (0..60)
            .map(|i| match i {
                10..30 | 40..50 => -10.0,
                30..40 => 10.0,
                _ => 0.0,
            })
            .collect();
        // `left` holds while the yaw is under 0; `wiggle` over the whole pulse.
        let set = yaw_rules(&[
            ("left", "yaw < 0", None, "abs(event_integral(yaw))"),
            ("wiggle", "abs(yaw) > 5", None, "event_integral(abs(yaw)) / 2"),
            ("right", "yaw > 0", None, "abs(event_integral(yaw))"),
        ]);
        let found = set.detect(&yaw_segment(&yaw)).unwrap();
        let names = |f: &[Found]| {
            f.iter().map(|f| (set.rules[f.rule].event.as_str(), f.start / 100_000_000)).collect::<Vec<_>>()
        };
        // The wiggle (score 20) overlaps all three: the first left (19: its end instant, the
        // first where it no longer holds, is the right's first), the right (9) and the second
        // left (10).
        assert_eq!(names(&found), [("wiggle", 10)], "{found:?}");
        let w = &found[0];
        assert_eq!(w.score, Some(20.0));
        let lost: Vec<(&str, Option<f64>)> =
            w.suppressed.iter().map(|(r, s)| (set.rules[*r].event.as_str(), *s)).collect();
        assert_eq!(lost.len(), 3, "{lost:?}");
        assert!(lost.contains(&("left", Some(19.0))) && lost.contains(&("right", Some(9.0))), "{lost:?}");
        // Without the wiggle, left and right do not overlap: all three stay, nothing suppressed.
        let set = yaw_rules(&[
            ("left", "yaw < 0", None, "abs(event_integral(yaw))"),
            ("right", "yaw > 0", None, "abs(event_integral(yaw))"),
        ]);
        let mut found = set.detect(&yaw_segment(&yaw)).unwrap();
        found.sort_by_key(|f| f.start);
        let names: Vec<(&str, i64)> =
            found.iter().map(|f| (set.rules[f.rule].event.as_str(), f.start / 100_000_000)).collect();
        assert_eq!(names, [("left", 10), ("right", 30), ("left", 40)]);
        assert!(found.iter().all(|f| f.suppressed.is_empty()));
    }

    #[test]
    fn keep_if_judges_each_event_as_a_whole() {
        // Two left lobes: 20 degrees, then 5.
        let yaw: Vec<f64> = (0..60)
            .map(|i| match i {
                10..30 => -10.0,
                40..45 => -10.0,
                _ => 0.0,
            })
            .collect();
        let set = yaw_rules(&[("turn", "yaw < 0", Some("event_integral(yaw) <= -15"), "abs(event_integral(yaw))")]);
        let found = set.detect(&yaw_segment(&yaw)).unwrap();
        assert_eq!(found.len(), 1, "{found:?}");
        assert_eq!((found[0].start, found[0].end), (1_000_000_000, 3_000_000_000));
        // The event's instants run to its end instant (the first where `exit` holds): 21 of them.
        assert_eq!(found[0].score, Some(20.0));
        // A dropout inside the lobe leaves its integral unknown: the event is kept, unscored.
        let mut s = Samples::new(1);
        for (i, y) in yaw.iter().enumerate().filter(|(i, _)| !(15..25).contains(i)) {
            s.t.push(i as i64 * 100_000_000);
            s.values[0].push(Some(*y));
        }
        let signals = [Signal { name: "yaw".into(), ty: Ty::Number, only_while: None }];
        let r = Resampler { period_ns: 100_000_000, gap_periods: 5.0, max_gap_ns: None, segment_gap_ns: 2_000_000_000 };
        let found = set.detect(&r.segments(&s, &signals)).unwrap();
        assert_eq!(found.iter().map(|f| (f.start, f.score)).collect::<Vec<_>>(), [(1_000_000_000, None)]);
    }
}
