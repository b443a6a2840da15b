//! CAN: DBC loading, log readers, vectorised signal decoding and the tables built from it.

pub mod dbc;
pub mod decode;
pub mod encode;
pub mod kinematics;
pub mod reader;

use std::collections::HashMap;
use std::sync::{Arc, OnceLock};

use arrow::array::{
    ArrayRef, AsArray, DictionaryArray, Float64Array, Int32Array, StringArray, TimestampNanosecondArray, UInt8Array,
    UInt32Array,
};
use arrow::datatypes::{
    DataType, Field, Int32Type, Schema, SchemaRef, TimeUnit, TimestampNanosecondType, UInt8Type, UInt32Type,
};
use arrow::record_batch::RecordBatch;

use dbc::Database;
use decode::{FrameView, MessageColumns};

/// `timestamp[ns, UTC]`, the type of every absolute time column.
pub fn time_type() -> DataType {
    DataType::Timestamp(TimeUnit::Nanosecond, Some("UTC".into()))
}

fn dict_type() -> DataType {
    DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8))
}

/// Schema of raw frame batches: `time, bus, message_id, data`.
pub fn frames_schema() -> SchemaRef {
    static S: OnceLock<SchemaRef> = OnceLock::new();
    S.get_or_init(|| {
        Arc::new(Schema::new(vec![
            Field::new("time", time_type(), false),
            Field::new("bus", DataType::UInt8, false),
            Field::new("message_id", DataType::UInt32, false),
            Field::new("data", DataType::Binary, false),
        ]))
    })
    .clone()
}

/// Schema of the long decoded-signals table.
pub fn signals_schema() -> SchemaRef {
    static S: OnceLock<SchemaRef> = OnceLock::new();
    S.get_or_init(|| {
        Arc::new(Schema::new(vec![
            Field::new("time", time_type(), false),
            Field::new("bus", DataType::UInt8, false),
            Field::new("message_id", DataType::UInt32, false),
            Field::new("message", dict_type(), false),
            Field::new("signal", dict_type(), false),
            Field::new("value", DataType::Float64, false),
        ]))
    })
    .clone()
}

/// Schema of the signals table with `label` (`choices: true`): the value table's name of each
/// value, null where it has none.
pub fn labelled_signals_schema() -> SchemaRef {
    static S: OnceLock<SchemaRef> = OnceLock::new();
    S.get_or_init(|| {
        let mut f: Vec<Field> = signals_schema().fields().iter().map(|f| f.as_ref().clone()).collect();
        f.push(Field::new("label", dict_type(), true));
        Arc::new(Schema::new(f))
    })
    .clone()
}

/// Borrows the columns of a frames batch.
pub fn frame_view(batch: &RecordBatch) -> FrameView<'_> {
    let data = batch.column(3).as_binary::<i32>();
    FrameView {
        time_ns: batch.column(0).as_primitive::<TimestampNanosecondType>().values(),
        bus: batch.column(1).as_primitive::<UInt8Type>().values(),
        id: batch.column(2).as_primitive::<UInt32Type>().values(),
        offsets: data.value_offsets(),
        data: data.value_data(),
    }
}

/// Builds the long signals table of decoded messages. Rows are grouped by message, then by
/// signal in DBC order, each group in frame order; absent signals (short frames, other
/// multiplexor values) have no row.
pub struct SignalTable {
    message_names: ArrayRef,
    signal_names: ArrayRef,
    signal_base: Vec<i32>,
    /// With `label`: the value tables' names, and per (message, signal) raw value to a key.
    labels: Option<Labels>,
}

struct Labels {
    names: ArrayRef,
    /// Per (message, signal): its factor and offset (to take the raw value back from the
    /// physical one) and raw value to the key of its name.
    keys: HashMap<(usize, usize), LabelKeys>,
}

/// A signal's factor, offset, and raw value to the key of its name.
type LabelKeys = (f64, f64, HashMap<i64, i32>);

impl SignalTable {
    /// Prepares the dictionaries for `db`.
    pub fn new(db: &Database) -> Self {
        let message_names: ArrayRef =
            Arc::new(StringArray::from_iter_values(db.messages.iter().map(|m| m.name.as_str())));
        let mut base = Vec::with_capacity(db.messages.len());
        let mut names = Vec::new();
        for m in &db.messages {
            base.push(names.len() as i32);
            names.extend(m.signals.iter().map(|s| s.name.as_str()));
        }
        Self {
            message_names,
            signal_names: Arc::new(StringArray::from_iter_values(names)),
            signal_base: base,
            labels: None,
        }
    }

    /// As [`SignalTable::new`], with a `label` column: the name the signal's value table
    /// (`VAL_`) gives its raw value (null where there is none), as cantools' `decode_choices`.
    pub fn with_labels(db: &Database) -> Self {
        let mut names: Vec<&str> = Vec::new();
        let mut keys: HashMap<(usize, usize), LabelKeys> = HashMap::new();
        let mut tables: Vec<_> = db.choices.iter().collect();
        tables.sort_by_key(|(k, _)| **k);
        for (k, table) in tables {
            let mut entries: Vec<_> = table.iter().collect();
            entries.sort();
            let map = entries
                .into_iter()
                .map(|(raw, name)| {
                    names.push(name);
                    (*raw, names.len() as i32 - 1)
                })
                .collect();
            let s = &db.messages[k.0].signals[k.1];
            // A float signal's value table would name bit patterns: none is given.
            if matches!(s.kind, dbc::RawKind::Unsigned | dbc::RawKind::Signed) && s.factor != 0.0 {
                keys.insert(*k, (s.factor, s.offset, map));
            }
        }
        let labels = Labels { names: Arc::new(StringArray::from_iter_values(names)), keys };
        Self { labels: Some(labels), ..Self::new(db) }
    }

    /// The schema of its batches.
    pub fn schema(&self) -> SchemaRef {
        if self.labels.is_some() { labelled_signals_schema() } else { signals_schema() }
    }

    /// One record batch of all present signal values.
    pub fn build(&self, frames: &FrameView<'_>, decoded: &[MessageColumns]) -> RecordBatch {
        let total: usize = decoded.iter().flat_map(|m| m.signals.iter()).map(|s| s.count()).sum();
        let mut time = Vec::with_capacity(total);
        let mut bus = Vec::with_capacity(total);
        let mut id = Vec::with_capacity(total);
        let mut msg = Vec::with_capacity(total);
        let mut sig = Vec::with_capacity(total);
        let mut value = Vec::with_capacity(total);
        let mut label: Vec<Option<i32>> = Vec::new();
        let (mut m_time, mut m_bus) = (Vec::new(), Vec::new());
        for m in decoded {
            // Times and buses of the message's frames, gathered once and copied per signal.
            m_time.clear();
            m_bus.clear();
            m_time.extend(m.rows.iter().map(|&r| frames.time_ns[r as usize]));
            m_bus.extend(m.rows.iter().map(|&r| frames.bus[r as usize]));
            let frame_id = frames.id[m.rows[0] as usize];
            for (si, col) in m.signals.iter().enumerate() {
                let sig_key = self.signal_base[m.message] + si as i32;
                let before = value.len();

                if let Some(valid) = &col.valid {
                    for (k, &ok) in valid.iter().enumerate() {
                        if ok {
                            time.push(m_time[k]);
                            bus.push(m_bus[k]);
                            value.push(col.values[k]);
                        }
                    }
                } else {
                    time.extend_from_slice(&m_time);
                    bus.extend_from_slice(&m_bus);
                    value.extend_from_slice(&col.values);
                }
                let n = value.len() - before;
                if let Some(l) = &self.labels {
                    match l.keys.get(&(m.message, si)) {
                        Some((f, o, names)) => label.extend(value[before..].iter().map(|&v| {
                            let raw = ((v - o) / f).round().clamp(-9e18, 9e18) as i64;
                            names.get(&raw).copied()
                        })),
                        None => label.resize(label.len() + n, None),
                    }
                }
                id.resize(id.len() + n, frame_id);
                msg.resize(msg.len() + n, m.message as i32);
                sig.resize(sig.len() + n, sig_key);
            }
        }
        let dict = |keys: Vec<i32>, values: &ArrayRef| -> ArrayRef {
            Arc::new(
                DictionaryArray::<Int32Type>::try_new(Int32Array::from(keys), values.clone())
                    .expect("dictionary keys in range"),
            )
        };
        let cols: Vec<ArrayRef> = vec![
            Arc::new(TimestampNanosecondArray::from(time).with_timezone("UTC")),
            Arc::new(UInt8Array::from(bus)),
            Arc::new(UInt32Array::from(id)),
            dict(msg, &self.message_names),
            dict(sig, &self.signal_names),
            Arc::new(Float64Array::from(value)),
        ];
        let mut cols = cols;
        if let Some(l) = &self.labels {
            let keys = Int32Array::from(label);
            cols.push(Arc::new(
                DictionaryArray::<Int32Type>::try_new(keys, l.names.clone()).expect("label keys in range"),
            ));
        }
        RecordBatch::try_new(self.schema(), cols).expect("signals schema")
    }
}
