//! `can_decode`: decodes frames through a DBC into the long signals table and, from a mapping
//! in the pipeline, the kinematics table.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use arrow::record_batch::RecordBatch;
use serde::Deserialize;

use super::StageKind;
use crate::can::dbc::Database;
use crate::can::decode::decode_all;
use crate::can::kinematics::{self, KinematicsMap, LeadRule, NUMERIC_COLUMNS, SignalSource};
use crate::can::{SignalTable, frame_view};
use crate::config::de::{list, suggest};
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::domain::schema::TableKind;
use crate::stage::{DriveCtx, InputMode, InputSlot, Instance, Operator, Out, Port, Stage, WorkerCtx};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "can_decode",
    inputs: &[InputSlot { name: "input", tables: Some(&[TableKind::CanFrames]), mode: InputMode::Streamed }],
    parse,
    keys: super::keys_of::<RawSpec>,
    counters: &[],
};

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct RawSpec {
    /// The DBC file (relative to the pipeline file).
    dbc: PathBuf,
    /// Decode only frames of these buses (default: all).
    #[serde(default)]
    buses: Option<Vec<u8>>,
    /// Build the paper's kinematics table: which message and signal gives each label.
    #[serde(default)]
    kinematics: Option<RawKinematics>,
    /// A `label` column in the signals table: the name the DBC's value table gives each value.
    #[serde(default)]
    choices: bool,
}

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct RawKinematics {
    /// Take the kinematics only from these buses (default: the stage's `buses`).
    #[serde(default)]
    buses: Option<Vec<u8>>,
    /// The signal of the car's speed.
    #[serde(default)]
    speed_kmh: Option<RawColumn>,
    /// The signal of the yaw rate.
    #[serde(default)]
    yaw_rate_dps: Option<RawColumn>,
    /// The signal of the distance to the lead car.
    #[serde(default)]
    lead_distance_m: Option<RawColumn>,
    /// The signal of the lead car's speed relative to the car's.
    #[serde(default)]
    lead_rel_speed_kmh: Option<RawColumn>,
    /// The signal whose value says whether a lead car is present.
    #[serde(default)]
    lead_present: Option<RawLead>,
}

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct RawColumn {
    /// The DBC message.
    message: String,
    /// The signal of that message.
    signal: String,
    /// The unit the signal is in (default: the DBC's); converted to the column's unit.
    #[serde(default)]
    unit: Option<String>,
    /// Extra factor applied after unit conversion (for example -1 to flip a sign convention).
    #[serde(default = "one")]
    scale: f64,
    /// Added after the unit conversion and `scale`.
    #[serde(default)]
    offset: f64,
}

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct RawLead {
    /// The DBC message.
    message: String,
    /// The signal of that message.
    signal: String,
    /// No lead car where the signal is at least this (the radar's "nothing" distance).
    no_lead_at_least: f64,
}

fn one() -> f64 {
    1.0
}

/// Validated `can_decode` configuration.
#[derive(Debug, Clone)]
pub struct CanDecodeSpec {
    /// The DBC file.
    pub dbc_path: PathBuf,
    /// The loaded DBC.
    pub db: Arc<Database>,
    /// Buses to decode (default: all).
    pub buses: Option<Vec<u8>>,
    /// The kinematics mapping and the buses it reads.
    pub kinematics: Option<(KinematicsMap, Option<Vec<u8>>)>,
    /// The signals table has a `label` column.
    pub choices: bool,
}

fn parse(node: &Node, ctx: &mut Ctx<'_>, _inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let raw: RawSpec = stage_config(node, ctx.problems)?;
    let dbc_pos = node.get("dbc").map_or(node.pos, |(_, v)| v.pos);
    let path = ctx.resolve(&raw.dbc);
    if !ctx.problems.require_path(dbc_pos, "DBC file", &path, false) {
        return None;
    }
    let loaded = ctx
        .dbc_cache
        .entry(path.clone())
        .or_insert_with(|| Database::load(&path).map(Arc::new).map_err(|e| e.to_string()));
    let db = match loaded {
        Ok(db) => {
            for w in &db.warnings {
                ctx.warnings.push(format!("{}: {w}", path.display()));
            }
            db.clone()
        }
        Err(e) => {
            let e = e.clone();
            ctx.problems.at(dbc_pos, e);
            return None;
        }
    };
    let kinematics = match &raw.kinematics {
        None => None,
        Some(k) => Some((resolve_kinematics(k, node.get("kinematics").map(|(_, v)| v), &db, ctx)?, k.buses.clone())),
    };
    Some(Arc::new(CanDecode::new(CanDecodeSpec {
        dbc_path: path,
        db,
        buses: raw.buses,
        kinematics,
        choices: raw.choices,
    })))
}

fn locate<'a>(node: Option<&'a Node>, key: &str) -> Option<&'a Node> {
    node?.get(key).map(|(_, v)| v)
}

fn find_signal(db: &Database, message: &str, signal: &str, at: &Node, ctx: &mut Ctx<'_>) -> Option<(usize, usize)> {
    let pos_of = |k: &str| locate(Some(at), k).map_or(at.pos, |n| n.pos);
    let Some(mi) = db.messages.iter().position(|m| m.name == message) else {
        let hint = suggest(message, db.messages.iter().map(|m| m.name.as_str()))
            .map(|s| format!(", did you mean `{s}`?"))
            .unwrap_or_default();
        ctx.problems.at(pos_of("message"), format!("message `{message}` is not in the DBC{hint}"));
        return None;
    };
    let m = &db.messages[mi];
    let Some(si) = m.signals.iter().position(|s| s.name == signal) else {
        let names: Vec<&str> = m.signals.iter().map(|s| s.name.as_str()).collect();
        let hint = match suggest(signal, names.iter().copied()) {
            Some(s) => format!(", did you mean `{s}`?"),
            None => format!("; it has {}", list(&names)),
        };
        ctx.problems.at(pos_of("signal"), format!("message `{message}` has no signal `{signal}`{hint}"));
        return None;
    };
    Some((mi, si))
}

fn resolve_kinematics(
    k: &RawKinematics,
    node: Option<&Node>,
    db: &Database,
    ctx: &mut Ctx<'_>,
) -> Option<KinematicsMap> {
    let mut map = KinematicsMap::default();
    let mut ok = true;
    let cols = [&k.speed_kmh, &k.yaw_rate_dps, &k.lead_distance_m, &k.lead_rel_speed_kmh];
    for (ci, (name, col)) in NUMERIC_COLUMNS.iter().zip(cols).enumerate() {
        let Some(col) = col else { continue };
        let at = locate(node, name).expect("key present");
        let Some((mi, si)) = find_signal(db, &col.message, &col.signal, at, ctx) else {
            ok = false;
            continue;
        };
        let dbc_unit = db.messages[mi].signals[si].unit.clone();
        let from = col.unit.clone().unwrap_or(dbc_unit);
        let to = kinematics::column_unit(name);
        let factor = match kinematics::unit_factor(&from, to) {
            Some(f) => f,
            None => {
                let pos = locate(Some(at), "unit").map_or(at.pos, |n| n.pos);
                let said = if col.unit.is_some() { "declared" } else { "the DBC's" };
                ctx.problems.at(pos, format!("cannot convert {said} unit `{from}` of `{}.{}` to {to} for `{name}`; declare the signal's `unit:` (for example km/h, m/s, mph, deg/s, rad/s, m)", col.message, col.signal));
                ok = false;
                continue;
            }
        };
        map.columns[ci] = Some(SignalSource { message: mi, signal: si, scale: factor * col.scale, offset: col.offset });
    }
    if let Some(l) = &k.lead_present {
        let at = locate(node, "lead_present").expect("key present");
        match find_signal(db, &l.message, &l.signal, at, ctx) {
            Some((mi, si)) => {
                map.lead = Some(LeadRule { message: mi, signal: si, no_lead_at_least: l.no_lead_at_least })
            }
            None => ok = false,
        }
    }
    if ok && map.columns.iter().all(Option::is_none) && map.lead.is_none() {
        ctx.problems.at(
            node.map_or(Default::default(), |n| n.pos),
            format!("`kinematics` maps no column; give any of {}, `lead_present`", list(&NUMERIC_COLUMNS)),
        );
        ok = false;
    }
    ok.then_some(map)
}

/// The validated stage.
#[derive(Debug)]
pub struct CanDecode {
    spec: CanDecodeSpec,
    ports: Vec<Port>,
}

impl CanDecode {
    /// The stage for `spec`: the `signals` port, and `kinematics` when mapped.
    pub fn new(spec: CanDecodeSpec) -> Self {
        let mut ports = vec![if spec.choices {
            Port::new("signals", TableKind::CanSignalsLabelled, crate::can::labelled_signals_schema())
        } else {
            Port::new("signals", TableKind::CanSignals, crate::can::signals_schema())
        }];
        if spec.kinematics.is_some() {
            ports.push(Port::new("kinematics", TableKind::Kinematics, kinematics::kinematics_schema()));
        }
        Self { spec, ports }
    }
}

impl Stage for CanDecode {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn can_database(&self) -> Option<&Arc<Database>> {
        Some(&self.spec.db)
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(CanDecoder::new(self.spec.clone())))
    }
}

/// The runtime decoder of one worker.
pub struct CanDecoder {
    spec: CanDecodeSpec,
    table: SignalTable,
    /// Per drive (by sequence number): whether a lead car was present at the last sample.
    lead_state: HashMap<u64, Option<bool>>,
}

impl CanDecoder {
    /// Builds the decoder.
    pub fn new(spec: CanDecodeSpec) -> Self {
        let table = if spec.choices { SignalTable::with_labels(&spec.db) } else { SignalTable::new(&spec.db) };
        Self { spec, table, lead_state: HashMap::new() }
    }

    /// Decodes one frame batch of drive `seq`; returns (port, batch) pairs (port 0 signals,
    /// 1 kinematics).
    pub fn process(&mut self, seq: u64, frames: &RecordBatch) -> Vec<(usize, RecordBatch)> {
        let view = frame_view(frames);
        let decoded = decode_all(&self.spec.db, &view, self.spec.buses.as_deref());
        let mut out = vec![(0, self.table.build(&view, &decoded))];
        if let Some((map, buses)) = &self.spec.kinematics {
            let state = self.lead_state.entry(seq).or_default();
            let kin = match buses {
                None => kinematics::build(map, &view, &decoded, state),
                Some(b) => {
                    let only: Vec<_> = decoded
                        .iter()
                        .filter_map(|m| {
                            let keep: Vec<usize> =
                                (0..m.rows.len()).filter(|&k| b.contains(&view.bus[m.rows[k] as usize])).collect();
                            (!keep.is_empty()).then(|| subset(m, &keep))
                        })
                        .collect();
                    kinematics::build(map, &view, &only, state)
                }
            };
            out.push((1, kin));
        }
        out
    }
}

impl Operator for CanDecoder {
    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, out: &mut Out) {
        for (port, b) in self.process(drive.seq, batch) {
            out.batch(port, b);
        }
    }

    fn on_drive_end(&mut self, drive: &DriveCtx, _out: &mut Out) {
        self.lead_state.remove(&drive.seq);
    }
}

fn subset(m: &crate::can::decode::MessageColumns, keep: &[usize]) -> crate::can::decode::MessageColumns {
    crate::can::decode::MessageColumns {
        message: m.message,
        rows: keep.iter().map(|&k| m.rows[k]).collect(),
        signals: m
            .signals
            .iter()
            .map(|s| crate::can::decode::SignalColumn {
                values: keep.iter().map(|&k| s.values[k]).collect(),
                valid: s.valid.as_ref().map(|v| keep.iter().map(|&k| v[k]).collect()),
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::harness::Harness;

    fn demo(path: &str) -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/demo").join(path)
    }

    fn frames(log: &str) -> Vec<RecordBatch> {
        let mut r = crate::can::reader::LogReader::open(&demo(log), crate::can::reader::LogFormat::Auto, 500).unwrap();
        let mut out = Vec::new();
        while let Some(b) = r.next_batch().unwrap() {
            out.push(b);
        }
        out
    }

    fn stage() -> CanDecode {
        let db = Arc::new(Database::load(&demo("dashflow_demo.dbc")).unwrap());
        let m = |name: &str, sig: &str| {
            let mi = db.messages.iter().position(|x| x.name == name).unwrap();
            let si = db.messages[mi].signals.iter().position(|s| s.name == sig).unwrap();
            (mi, si)
        };
        let mut map = KinematicsMap::default();
        let (mi, si) = m("SPEED", "SPEED");
        map.columns[0] = Some(SignalSource { message: mi, signal: si, scale: 1.0, offset: 0.0 });
        let (mi, si) = m("DSU_CRUISE", "LEAD_DISTANCE");
        map.columns[2] = Some(SignalSource { message: mi, signal: si, scale: 1.0, offset: 0.0 });
        map.lead = Some(LeadRule { message: mi, signal: si, no_lead_at_least: 252.0 });
        CanDecode::new(CanDecodeSpec {
            dbc_path: demo("dashflow_demo.dbc"),
            db,
            buses: None,
            kinematics: Some((map, None)),
            choices: false,
        })
    }

    fn pretty(out: &Out, port: usize) -> RecordBatch {
        let b: Vec<RecordBatch> = out.batches.iter().filter(|(p, _)| *p == port).map(|(_, b)| b.clone()).collect();
        arrow::compute::concat_batches(&b[0].schema(), &b).unwrap()
    }

    // Per-drive state (whether a lead car was present at the last sample) is kept per drive:
    // two drives whose batches interleave decode as they do one after the other.
    #[test]
    fn interleaved_drives_decode_as_separate_ones() {
        let (a, b) = (frames("drives/drive_a/can.csv"), frames("drives/drive_b/can.log"));
        let (da, db) = (DriveCtx::new(0, "a", "."), DriveCtx::new(1, "b", "."));
        let st = stage();
        let alone_a = Harness::new(&st).drive(&da, &a.iter().map(|x| (0, x.clone())).collect::<Vec<_>>());
        let alone_b = Harness::new(&st).drive(&db, &b.iter().map(|x| (0, x.clone())).collect::<Vec<_>>());
        let mut h = Harness::new(&st);
        let (mut oa, mut ob) = (h.start(&da), h.start(&db));
        for i in 0..a.len().max(b.len()) {
            if let Some(x) = a.get(i) {
                crate::stage::harness::merge(&mut oa, h.batch(&da, 0, x));
            }
            if let Some(x) = b.get(i) {
                crate::stage::harness::merge(&mut ob, h.batch(&db, 0, x));
            }
        }
        h.end(&da);
        h.end(&db);
        for port in [0, 1] {
            assert_eq!(pretty(&oa, port), pretty(&alone_a, port));
            assert_eq!(pretty(&ob, port), pretty(&alone_b, port));
        }
        assert!(oa.batches.iter().any(|(p, b)| *p == 1 && b.num_rows() > 0));
    }
}
