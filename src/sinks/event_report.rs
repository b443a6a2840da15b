//! The evaluation report of an event matches table (what an `event_eval` stage writes): after
//! the run, per source of the found events and event type, how many reference and found
//! events, precision, recall, how many matches had start and end within the tolerance, and the
//! mean and largest start and end errors; written beside the table as `_summary.parquet`,
//! `_report.md` and `_report.json`.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, Float64Array, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Float64Type, Schema};
use parquet::arrow::ArrowWriter;
use serde_json::json;

/// The counts and errors of one source and event type.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Cell {
    /// Reference events.
    pub reference: u64,
    /// Found events.
    pub found: u64,
    /// Matched pairs.
    pub hits: u64,
    /// Matches with start and end within the tolerance.
    pub on_time: u64,
    /// Reference events the source could not observe (not scored).
    pub unobserved: u64,
    /// Sums and maxima of |start error| and |end error| over the matches, s.
    pub start_err: (f64, f64),
    /// As `start_err`, of the ends.
    pub end_err: (f64, f64),
    /// Of a negative manoeuvre (a reference's manoeuvre that is no event): how many.
    pub negatives: u64,
    /// How many of them had an event found on them.
    pub negatives_hit: u64,
    /// The events found on them, by type.
    pub on_negatives: BTreeMap<String, u64>,
}

impl Cell {
    /// Matched found events over found events.
    pub fn precision(&self) -> Option<f64> {
        (self.found > 0).then(|| self.hits as f64 / self.found as f64)
    }

    /// Matched reference events over reference events.
    pub fn recall(&self) -> Option<f64> {
        (self.reference > 0).then(|| self.hits as f64 / self.reference as f64)
    }

    fn mean(sum: f64, n: u64) -> Option<f64> {
        (n > 0).then(|| sum / n as f64)
    }
}

/// The report: (source, reference, event) -> cell.
#[derive(Debug, Default)]
pub struct Report {
    /// The cells.
    pub cells: BTreeMap<(String, String, String), Cell>,
}

impl Report {
    /// Adds the rows of a matches batch.
    pub fn add(&mut self, b: &RecordBatch) {
        let s = |n: &str| b.column_by_name(n).map(|c| c.as_string::<i32>().clone());
        let f = |n: &str| b.column_by_name(n).map(|c| c.as_primitive::<Float64Type>().clone());
        let (Some(event), Some(source), Some(reference), Some(outcome)) =
            (s("event"), s("source"), s("reference"), s("outcome"))
        else {
            return;
        };
        let (se, ee) = (f("start_error_s"), f("end_error_s"));
        let on_time = b.column_by_name("within_tolerance").map(|c| c.as_boolean().clone());
        let negative = s("negative");
        let found = b.column_by_name("found_start");
        for i in 0..b.num_rows() {
            let key = |e: &str| (source.value(i).to_string(), reference.value(i).to_string(), e.to_string());
            if let Some(n) = negative.as_ref().filter(|n| n.is_valid(i) && outcome.value(i) == "spurious") {
                *self
                    .cells
                    .entry(key(n.value(i)))
                    .or_default()
                    .on_negatives
                    .entry(event.value(i).into())
                    .or_default() += 1;
            }
            let c = self.cells.entry(key(event.value(i))).or_default();
            match outcome.value(i) {
                "hit" => {
                    c.hits += 1;
                    c.found += 1;
                    c.reference += 1;
                    c.on_time += on_time.as_ref().is_some_and(|a| a.is_valid(i) && a.value(i)) as u64;
                    for (acc, col) in [(&mut c.start_err, &se), (&mut c.end_err, &ee)] {
                        if let Some(x) = col.as_ref().filter(|a| a.is_valid(i)).map(|a| a.value(i).abs()) {
                            acc.0 += x;
                            acc.1 = acc.1.max(x);
                        }
                    }
                }
                "spurious" => c.found += 1,
                "unobserved" => c.unobserved += 1,
                "negative" => {
                    c.negatives += 1;
                    c.negatives_hit += found.is_some_and(|a| a.is_valid(i)) as u64;
                }
                _ => c.reference += 1,
            }
        }
    }

    /// The Markdown tables, one per source.
    pub fn markdown(&self) -> String {
        let mut md = String::from("# Events against the reference\n\n");
        md.push_str("Per event type: reference and found events, precision (found events that match one of the reference), recall (reference events found), matches with start and end both within the tolerance, the mean / largest start and end errors of the matches in seconds, and the reference events whose start or end the source could not observe (a data gap; not scored).\n");
        let mut last = None;
        for ((source, reference, event), c) in self.events() {
            if last != Some((source, reference)) {
                md.push_str(&format!(
                    "\n## `{source}` against `{reference}`\n\n| Event | Reference | Found | Precision | Recall | On time | Start error (mean / max) | End error (mean / max) | Unobserved |\n|---|---|---|---|---|---|---|---|---|\n"
                ));
                last = Some((source, reference));
            }
            let p = |x: Option<f64>| x.map_or("–".to_string(), |v| format!("{v:.3}"));
            let err = |e: (f64, f64)| match Cell::mean(e.0, c.hits) {
                Some(m) => format!("{m:.2} / {:.2}", e.1),
                None => "–".into(),
            };
            let note = if c.reference == 0 { " (not in the reference)" } else { "" };
            md.push_str(&format!(
                "| {event}{note} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                c.reference,
                c.found,
                p(c.precision()),
                p(c.recall()),
                c.on_time,
                err(c.start_err),
                err(c.end_err),
                c.unobserved
            ));
        }
        md.push_str(&self.negatives_markdown());
        md
    }

    /// The cells of event types (not of negative manoeuvres).
    fn events(&self) -> impl Iterator<Item = (&(String, String, String), &Cell)> {
        self.cells.iter().filter(|(_, c)| c.negatives == 0)
    }

    /// The negatives' table: per source and manoeuvre, how many, how many with an event on
    /// them, and those events by type.
    fn negatives_markdown(&self) -> String {
        let mut md = String::new();
        let mut last = None;
        for ((source, reference, kind), c) in self.cells.iter().filter(|(_, c)| c.negatives > 0) {
            if last != Some((source, reference)) {
                md.push_str(&format!(
                    "\n## Negatives: `{source}` on the manoeuvres of `{reference}` that are no event\n\n| Manoeuvre | Scripted | With an event | Events on them |\n|---|---|---|---|\n"
                ));
                last = Some((source, reference));
            }
            let on: Vec<String> = c.on_negatives.iter().map(|(e, n)| format!("{e} {n}")).collect();
            let on = if on.is_empty() { "–".to_string() } else { on.join(", ") };
            md.push_str(&format!("| {kind} | {} | {} | {on} |\n", c.negatives, c.negatives_hit));
        }
        md
    }

    /// The same numbers as JSON.
    pub fn json(&self) -> serde_json::Value {
        let negatives: Vec<serde_json::Value> = self
            .cells
            .iter()
            .filter(|(_, c)| c.negatives > 0)
            .map(|((source, reference, kind), c)| {
                json!({
                    "source": source, "reference": reference, "manoeuvre": kind,
                    "scripted": c.negatives, "with_an_event": c.negatives_hit, "events_on_them": c.on_negatives,
                })
            })
            .collect();
        let rows: Vec<serde_json::Value> = self
            .events()
            .map(|((source, reference, event), c)| {
                json!({
                    "source": source, "reference": reference, "event": event,
                    "reference_events": c.reference, "found_events": c.found, "hits": c.hits, "on_time": c.on_time, "unobserved": c.unobserved,
                    "precision": c.precision(), "recall": c.recall(),
                    "mean_abs_start_error_s": Cell::mean(c.start_err.0, c.hits), "max_abs_start_error_s": (c.hits > 0).then_some(c.start_err.1),
                    "mean_abs_end_error_s": Cell::mean(c.end_err.0, c.hits), "max_abs_end_error_s": (c.hits > 0).then_some(c.end_err.1),
                })
            })
            .collect();
        json!({ "events": rows, "negatives": negatives })
    }

    /// The summary as a batch.
    pub fn batch(&self) -> RecordBatch {
        let (keys, cells): (Vec<&(String, String, String)>, Vec<&Cell>) = self.events().unzip();
        let s = |f: &dyn Fn(&(String, String, String)) -> &str| -> ArrayRef {
            Arc::new(StringArray::from_iter_values(keys.iter().map(|k| f(k))))
        };
        let u = |f: &dyn Fn(&Cell) -> u64| -> ArrayRef {
            Arc::new(UInt64Array::from_iter_values(cells.iter().map(|c| f(c))))
        };
        let x = |f: &dyn Fn(&Cell) -> Option<f64>| -> ArrayRef {
            Arc::new(cells.iter().map(|c| f(c)).collect::<Float64Array>())
        };
        let mean = |e: fn(&Cell) -> (f64, f64)| move |c: &Cell| Cell::mean(e(c).0, c.hits);
        let max = |e: fn(&Cell) -> (f64, f64)| move |c: &Cell| (c.hits > 0).then_some(e(c).1);
        let fields = [
            ("source", DataType::Utf8),
            ("reference", DataType::Utf8),
            ("event", DataType::Utf8),
            ("reference_events", DataType::UInt64),
            ("found_events", DataType::UInt64),
            ("hits", DataType::UInt64),
            ("on_time", DataType::UInt64),
            ("unobserved", DataType::UInt64),
            ("precision", DataType::Float64),
            ("recall", DataType::Float64),
            ("mean_abs_start_error_s", DataType::Float64),
            ("max_abs_start_error_s", DataType::Float64),
            ("mean_abs_end_error_s", DataType::Float64),
            ("max_abs_end_error_s", DataType::Float64),
        ];
        let schema = Schema::new(fields.map(|(n, t)| Field::new(n, t.clone(), t == DataType::Float64)).to_vec());
        let cols = vec![
            s(&|k| &k.0),
            s(&|k| &k.1),
            s(&|k| &k.2),
            u(&|c| c.reference),
            u(&|c| c.found),
            u(&|c| c.hits),
            u(&|c| c.on_time),
            u(&|c| c.unobserved),
            x(&|c| c.precision()),
            x(&|c| c.recall()),
            x(&mean(|c| c.start_err)),
            x(&max(|c| c.start_err)),
            x(&mean(|c| c.end_err)),
            x(&max(|c| c.end_err)),
        ];
        RecordBatch::try_new(Arc::new(schema), cols).expect("summary schema")
    }
}

/// Reads the matches table at `table`.
pub fn read(table: &Path) -> Result<Report, String> {
    let mut report = Report::default();
    crate::sinks::bench::each_batch(table, &mut |batch| {
        report.add(batch);
        Ok(())
    })?;
    Ok(report)
}

/// Writes the report of the matches table at `table` beside it (each file atomically); returns
/// the Markdown.
pub fn write(table: &Path) -> Result<String, String> {
    let report = read(table)?;
    let md = report.markdown();
    crate::sinks::bench::put(table, "_report.md", md.as_bytes())?;
    let text = serde_json::to_string_pretty(&report.json()).expect("json") + "\n";
    crate::sinks::bench::put(table, "_report.json", text.as_bytes())?;
    let batch = report.batch();
    let mut buf = Vec::new();
    let mut w = ArrowWriter::try_new(&mut buf, batch.schema(), None).map_err(|e| e.to_string())?;
    w.write(&batch).and_then(|_| w.close().map(|_| ())).map_err(|e| e.to_string())?;
    crate::sinks::bench::put(table, "_summary.parquet", &buf)?;
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stages::event_eval::{Ev, match_events, matches_batch};

    #[test]
    fn precision_recall_and_errors_per_type() {
        let ev = |e: &str, s: &str, a: i64, b: i64| Ev {
            event: e.into(),
            source: s.into(),
            start: a,
            end: b,
            negative: false,
        };
        let s = 1_000_000_000;
        let truth = [ev("stop", "script", 10 * s, 20 * s), ev("stop", "script", 30 * s, 40 * s)];
        let found = [ev("stop", "gt", 10 * s + s / 5, 21 * s), ev("turn", "gt", 50 * s, 55 * s)];
        let mut r = Report::default();
        let observed = std::collections::BTreeMap::from([("gt".to_string(), vec![(0, 100 * s)])]);
        r.add(&matches_batch(&match_events(&found, &truth, &observed), s / 2));
        let stop = &r.cells[&("gt".into(), "script".into(), "stop".into())];
        assert_eq!((stop.reference, stop.found, stop.hits, stop.on_time), (2, 1, 1, 0));
        assert_eq!((stop.precision(), stop.recall()), (Some(1.0), Some(0.5)));
        assert!((stop.start_err.1 - 0.2).abs() < 1e-9 && (stop.end_err.1 - 1.0).abs() < 1e-9);
        let md = r.markdown();
        assert!(md.contains("| stop | 2 | 1 | 1.000 | 0.500 | 0 | 0.20 / 0.20 | 1.00 / 1.00 | 0 |"), "{md}");
        assert!(md.contains("| turn (not in the reference) | 0 | 1 | 0.000 | – |"), "{md}");
        assert_eq!(r.batch().num_rows(), 2);
    }
}
