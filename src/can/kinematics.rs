//! The kinematics table: the paper's five attributes, read from decoded CAN signals through a
//! mapping declared in the pipeline, converted to the columns' units.

use std::sync::{Arc, OnceLock};

use arrow::array::{ArrayRef, BooleanArray, Float64Array, TimestampNanosecondArray, UInt8Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use arrow::record_batch::RecordBatch;

use super::decode::{FrameView, MessageColumns};
use super::time_type;

/// The numeric kinematics columns, in schema order.
pub const NUMERIC_COLUMNS: [&str; 4] = ["speed_kmh", "yaw_rate_dps", "lead_distance_m", "lead_rel_speed_kmh"];

/// Schema of the kinematics table.
pub fn kinematics_schema() -> SchemaRef {
    static S: OnceLock<SchemaRef> = OnceLock::new();
    S.get_or_init(|| {
        Arc::new(Schema::new(vec![
            Field::new("time", time_type(), false),
            Field::new("bus", DataType::UInt8, false),
            Field::new("speed_kmh", DataType::Float64, true),
            Field::new("yaw_rate_dps", DataType::Float64, true),
            Field::new("lead_present", DataType::Boolean, true),
            Field::new("lead_distance_m", DataType::Float64, true),
            Field::new("lead_rel_speed_kmh", DataType::Float64, true),
        ]))
    })
    .clone()
}

/// Where one column comes from, with its conversion to the column's unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SignalSource {
    /// Message index in the database.
    pub message: usize,
    /// Signal index within the message.
    pub signal: usize,
    /// `column = value * scale + offset`.
    pub scale: f64,
    /// See `scale`.
    pub offset: f64,
}

/// The rule that says whether a lead car is present.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LeadRule {
    /// Message index.
    pub message: usize,
    /// Signal index.
    pub signal: usize,
    /// Decoded values at or above this mean "no lead car" (the RAV4's 252 sentinel).
    pub no_lead_at_least: f64,
}

/// A resolved kinematics mapping.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct KinematicsMap {
    /// Sources of [`NUMERIC_COLUMNS`], in that order.
    pub columns: [Option<SignalSource>; 4],
    /// Lead presence rule.
    pub lead: Option<LeadRule>,
}

impl KinematicsMap {
    fn touches(&self, message: usize) -> bool {
        self.columns.iter().flatten().any(|c| c.message == message) || self.lead.is_some_and(|l| l.message == message)
    }
}

/// Builds kinematics rows: one per frame that carries a mapped signal, in frame order. Columns
/// the frame does not carry are null. `lead_state` is the last lead presence seen in this drive;
/// lead distance and relative speed are null whenever no lead car is present.
pub fn build(
    map: &KinematicsMap,
    frames: &FrameView<'_>,
    decoded: &[MessageColumns],
    lead_state: &mut Option<bool>,
) -> RecordBatch {
    struct Row {
        frame: u32,
        v: [Option<f64>; 4],
        lead: Option<bool>,
    }
    let mut rows: Vec<Row> = Vec::new();
    for m in decoded.iter().filter(|m| map.touches(m.message)) {
        for (k, &frame) in m.rows.iter().enumerate() {
            let mut row = Row { frame, v: [None; 4], lead: None };
            let mut any = false;
            for (ci, src) in map.columns.iter().enumerate() {
                if let Some(src) = src.filter(|s| s.message == m.message) {
                    let col = &m.signals[src.signal];
                    if col.is_valid(k) {
                        row.v[ci] = Some(col.values[k] * src.scale + src.offset);
                        any = true;
                    }
                }
            }
            if let Some(l) = map.lead.filter(|l| l.message == m.message) {
                let col = &m.signals[l.signal];
                if col.is_valid(k) {
                    row.lead = Some(col.values[k] < l.no_lead_at_least);
                    any = true;
                }
            }
            if any {
                rows.push(row);
            }
        }
    }
    // Messages were decoded one id at a time; restore file order (ties keep message order).
    rows.sort_by_key(|r| r.frame);
    let n = rows.len();
    let mut time = Vec::with_capacity(n);
    let mut bus = Vec::with_capacity(n);
    let mut cols: [Vec<Option<f64>>; 4] = Default::default();
    let mut lead = Vec::with_capacity(n);
    for r in &rows {
        time.push(frames.time_ns[r.frame as usize]);
        bus.push(frames.bus[r.frame as usize]);
        if r.lead.is_some() {
            *lead_state = r.lead;
        }
        let no_lead = map.lead.is_some() && *lead_state != Some(true);
        for (ci, c) in cols.iter_mut().enumerate() {
            // Distance and relative speed mean nothing without a lead car.
            let lead_col = ci >= 2;
            c.push(if lead_col && no_lead { None } else { r.v[ci] });
        }
        lead.push(r.lead);
    }
    let [speed, yaw, dist, rel] = cols;
    let arrays: Vec<ArrayRef> = vec![
        Arc::new(TimestampNanosecondArray::from(time).with_timezone("UTC")),
        Arc::new(UInt8Array::from(bus)),
        Arc::new(Float64Array::from(speed)),
        Arc::new(Float64Array::from(yaw)),
        Arc::new(BooleanArray::from(lead)),
        Arc::new(Float64Array::from(dist)),
        Arc::new(Float64Array::from(rel)),
    ];
    RecordBatch::try_new(kinematics_schema(), arrays).expect("kinematics schema")
}

/// Factor from a signal unit to a column unit, for the units CAN databases use.
pub fn unit_factor(from: &str, to: &str) -> Option<f64> {
    fn canon(u: &str) -> &str {
        match u.trim().to_ascii_lowercase().as_str() {
            "kph" | "km/h" | "kmh" | "kmph" => "km/h",
            "m/s" | "mps" | "m/sec" => "m/s",
            "mph" => "mph",
            "deg/s" | "dps" | "°/s" | "deg/sec" => "deg/s",
            "rad/s" => "rad/s",
            "m" | "meter" | "meters" => "m",
            "ft" | "feet" => "ft",
            "km" => "km",
            _ => "?",
        }
    }
    let si = |u: &str| -> Option<(&'static str, f64)> {
        Some(match canon(u) {
            "km/h" => ("speed", 1.0 / 3.6),
            "m/s" => ("speed", 1.0),
            "mph" => ("speed", 0.44704),
            "deg/s" => ("rate", 1.0),
            "rad/s" => ("rate", 180.0 / std::f64::consts::PI),
            "m" => ("length", 1.0),
            "ft" => ("length", 0.3048),
            "km" => ("length", 1000.0),
            _ => return None,
        })
    };
    let (qf, ff) = si(from)?;
    let (qt, ft) = si(to)?;
    if qf != qt {
        return None;
    }
    if canon(from) == canon(to) {
        return Some(1.0);
    }
    Some(ff / ft)
}

/// The unit each numeric column is in.
pub fn column_unit(column: &str) -> &'static str {
    match column {
        "speed_kmh" | "lead_rel_speed_kmh" => "km/h",
        "yaw_rate_dps" => "deg/s",
        _ => "m",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn units_convert() {
        assert_eq!(unit_factor("kph", "km/h"), Some(1.0));
        assert!((unit_factor("m/s", "km/h").unwrap() - 3.6).abs() < 1e-12);
        assert!((unit_factor("mph", "km/h").unwrap() - 1.609344).abs() < 1e-12);
        assert_eq!(unit_factor("m/s", "m"), None);
        assert_eq!(unit_factor("furlong", "m"), None);
    }
}
