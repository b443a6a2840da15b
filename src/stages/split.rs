//! `split`: puts each drive, whole, into one split (train / validation / test, or any names) and
//! adds a `split` column to its rows. Never one drive in two splits.
//!
//! ```yaml
//! - id: split
//!   type: split
//!   input: align
//!   fractions: { train: 0.86, validation: 0.14 }   # the paper's 15.5 h / 2.5 h
//!   by: drive                   # drive (default): a hash of the drive id; duration: hours
//!   salt: ""                    # another salt draws another split
//!   drives: { drive_007: validation }              # per-drive overrides
//! ```
//!
//! `by: drive` draws each drive on its own: `u = hash(salt, drive id)` in [0, 1) (FNV-1a 64 of
//! the salt, a zero byte and the id, then splitmix64's finaliser, top 53 bits), and the drive
//! goes to the first split (in name order) whose cumulative fraction exceeds `u`. A drive's
//! split never changes when others are added. `by: duration` balances hours instead: when the
//! pipeline is validated, each drive's length is read (the MP4 durations of its videos, else the
//! time span of its CAN logs) and drives, in hash order, go to the split furthest below its
//! share of the hours so far; adding drives can move others.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use serde::Deserialize;

use super::StageKind;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::stage::{
    Counter, DriveCtx, InputSlot, Instance, Issue, Operator, Out, Port, Reason, Report, Stage, StageCounts, WorkerCtx,
};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "split",
    inputs: &[InputSlot::ANY],
    parse,
    keys: super::keys_of::<SplitSpec>,
    counters: &[&DRIVES],
};

/// Drives per split (part `[split]`).
pub static DRIVES: Counter = Counter { name: "drives", about: "drives in each split" };

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
enum By {
    /// Each drive by a hash of its id: a drive's split never changes when others are added.
    #[default]
    Drive,
    /// Balance the hours of the splits.
    Duration,
}

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct SplitSpec {
    /// Split name to its share (the paper's 86 / 14).
    #[serde(default = "default_fractions")]
    fractions: BTreeMap<String, f64>,
    /// `drive`: each drive by a hash of its id; `duration`: balance the hours.
    #[serde(default)]
    by: By,
    /// Another salt draws another split.
    #[serde(default)]
    salt: String,
    /// Per-drive overrides: drive id to split.
    #[serde(default)]
    drives: BTreeMap<String, String>,
}

fn default_fractions() -> BTreeMap<String, f64> {
    BTreeMap::from([("train".to_string(), 0.86), ("validation".to_string(), 0.14)])
}

/// The draw of a drive: in [0, 1), uniform, the same on every machine.
pub fn draw(salt: &str, drive: &str) -> f64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in salt.bytes().chain([0u8]).chain(drive.bytes()) {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h ^= h >> 30;
    h = h.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h ^= h >> 27;
    h = h.wrapping_mul(0x94d0_49bb_1331_11eb);
    h ^= h >> 31;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

fn parse(node: &Node, ctx: &mut Ctx<'_>, inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: SplitSpec = stage_config(node, ctx.problems)?;
    let input = inputs.first()?;
    let mut ok = true;
    let sum: f64 = spec.fractions.values().sum();
    if spec.fractions.is_empty()
        || spec.fractions.values().any(|f| !(super::positive(*f) || *f == 0.0))
        || (sum - 1.0).abs() > 1e-6
    {
        ctx.problems.at(
            super::pos_of(node, "fractions"),
            format!("`fractions` must be at least 0 each and add up to 1; they add up to {sum}"),
        );
        ok = false;
    }
    for (drive, split) in &spec.drives {
        if !spec.fractions.contains_key(split) {
            let names: Vec<&str> = spec.fractions.keys().map(String::as_str).collect();
            ctx.problems.at(
                super::pos_of(node, "drives"),
                format!(
                    "drive `{drive}` is put in split `{split}`, which is not one of {}",
                    crate::config::de::list(&names)
                ),
            );
            ok = false;
        }
    }
    if input.schema.field_with_name("split").is_ok() {
        ctx.problems.at(node.pos, format!("input `{}` has a `split` column already", input.name));
        ok = false;
    }
    if !ok {
        return None;
    }
    let assigned = match spec.by {
        By::Drive => HashMap::new(),
        By::Duration => by_duration(&spec, node, ctx)?,
    };
    let mut fields: Vec<Field> = input.schema.fields().iter().map(|f| f.as_ref().clone()).collect();
    fields.push(Field::new("split", DataType::Utf8, false));
    let schema = Arc::new(Schema::new_with_metadata(fields, input.schema.metadata().clone()));
    Some(Arc::new(Split {
        ports: [Port::new("output", input.table, schema)],
        fractions: spec.fractions.into_iter().collect(),
        salt: spec.salt,
        balanced: spec.by == By::Duration,
        overrides: spec.drives.into_iter().chain(assigned).collect(),
    }))
}

/// `by: duration`: every drive of the fleet measured and assigned now.
fn by_duration(spec: &SplitSpec, node: &Node, ctx: &mut Ctx<'_>) -> Option<HashMap<String, String>> {
    let (drives, _) = match crate::run::drive::discover_spec(ctx.drives) {
        Ok(d) => d,
        Err(e) => {
            ctx.problems.at(super::pos_of(node, "by"), format!("`by: duration` needs the drives' lengths: {e}"));
            return None;
        }
    };
    let video = crate::run::drive::globset(&ctx.drives.video).ok()?;
    let can = crate::run::drive::globset(&ctx.drives.can).ok()?;
    let mut lengths: Vec<(f64, String, f64)> = drives
        .iter()
        .map(|t| {
            let d = t.ctx();
            let secs = drive_seconds(&d, &video, &can);
            (draw(&spec.salt, &t.id), t.id.clone(), secs)
        })
        .collect();
    lengths.sort_by(|a, b| a.0.total_cmp(&b.0).then_with(|| a.1.cmp(&b.1)));
    let mut hours: BTreeMap<&str, f64> = spec.fractions.keys().map(|k| (k.as_str(), 0.0)).collect();
    let mut total = 0.0;
    let mut out = HashMap::new();
    for (_, id, secs) in lengths {
        if let Some(fixed) = spec.drives.get(&id) {
            *hours.get_mut(fixed.as_str()).expect("checked") += secs;
            total += secs;
            continue;
        }
        total += secs;
        // The split furthest below its share once this drive is counted.
        let pick = spec
            .fractions
            .iter()
            .filter(|(_, f)| **f > 0.0)
            .map(|(k, f)| (k.as_str(), f * total - hours[k.as_str()]))
            .max_by(|a, b| a.1.total_cmp(&b.1).then_with(|| b.0.cmp(a.0)))
            .map(|(k, _)| k.to_string())
            .expect("a split with a positive fraction");
        *hours.get_mut(pick.as_str()).expect("split") += secs;
        out.insert(id, pick);
    }
    Some(out)
}

/// A drive's length, seconds: its videos' MP4 durations, else its CAN logs' time span.
pub fn drive_seconds(drive: &DriveCtx, video: &globset::GlobSet, can: &globset::GlobSet) -> f64 {
    let files = |g| crate::run::drive::drive_files(drive, g).unwrap_or_default();
    let v: i64 = files(video).iter().filter_map(|p| crate::video::mp4_duration_ns(p)).sum();
    if v > 0 {
        return v as f64 / 1e9;
    }
    files(can).iter().filter_map(|p| log_span_ns(p)).sum::<i64>() as f64 / 1e9
}

/// The time from the first to the last timestamp of a CAN log (libpanda CSV or candump), from
/// its first and last 64 KiB.
fn log_span_ns(path: &Path) -> Option<i64> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::File::open(path).ok()?;
    let len = f.metadata().ok()?.len();
    let mut head = vec![0u8; len.min(65536) as usize];
    f.read_exact(&mut head).ok()?;
    f.seek(SeekFrom::Start(len.saturating_sub(65536))).ok()?;
    let mut tail = Vec::new();
    f.read_to_end(&mut tail).ok()?;
    let time = |line: &[u8]| {
        let line = line.strip_prefix(b"(").unwrap_or(line);
        let end = line.iter().position(|&c| c == b',' || c == b')' || c == b' ').unwrap_or(line.len());
        crate::can::reader::parse_seconds_ns(&line[..end])
    };
    let first = head.split(|&c| c == b'\n').find_map(time)?;
    let last = tail.split(|&c| c == b'\n').rev().find_map(time)?;
    (last > first).then_some(last - first)
}

/// The validated stage.
#[derive(Debug, Clone)]
pub struct Split {
    ports: [Port; 1],
    fractions: Vec<(String, f64)>,
    salt: String,
    overrides: HashMap<String, String>,
    /// `by: duration`: the assignment is balanced over the fleet found at validation.
    balanced: bool,
}

impl Split {
    /// The split of a drive.
    pub fn of(&self, drive: &str) -> &str {
        if let Some(s) = self.overrides.get(drive) {
            return s;
        }
        let u = draw(&self.salt, drive);
        let mut acc = 0.0;
        for (name, f) in &self.fractions {
            acc += f;
            if u < acc {
                return name;
            }
        }
        // Rounding: the last split with a share.
        &self.fractions.iter().rev().find(|(_, f)| *f > 0.0).expect("a split").0
    }
}

impl Stage for Split {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn report(&self, c: &StageCounts<'_>) -> Report {
        let mut r = Report::default();
        let per: serde_json::Map<String, serde_json::Value> =
            c.by(&DRIVES).map(|(s, n)| (s.to_string(), n.into())).collect();
        if !per.is_empty() {
            let list: Vec<String> = per.iter().map(|(s, n)| format!("{s} {n}")).collect();
            r.line(format!("splits:      drives in {}", list.join(", ")));
        }
        r.field("drives_per_split", per);
        r
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(SplitOp { schema: self.ports[0].schema.clone(), stage: self.clone() }))
    }

    fn drive_state(&self, drive: &str) -> Option<String> {
        self.balanced.then(|| format!("split={}", self.of(drive)))
    }

    fn depends_on_fleet(&self) -> bool {
        self.balanced
    }
}

struct SplitOp {
    schema: SchemaRef,
    stage: Split,
}

impl Operator for SplitOp {
    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, out: &mut Out) {
        let split = self.stage.of(&drive.id);
        let mut cols: Vec<ArrayRef> = batch.columns().to_vec();
        cols.push(Arc::new(StringArray::from(vec![split; batch.num_rows()])));
        match RecordBatch::try_new(self.schema.clone(), cols) {
            Ok(b) => out.batch(0, b),
            Err(e) => out.issue(Issue::new(drive, Reason::StageFailed, format!("a batch does not fit: {e}"))),
        }
    }

    fn on_drive_start(&mut self, drive: &DriveCtx, out: &mut Out) {
        let split = self.stage.of(&drive.id);
        if self.stage.balanced && !self.stage.overrides.contains_key(&*drive.id) {
            out.issue(Issue::new(
                drive,
                Reason::StageFailed,
                format!(
                    "`by: duration`: the drive was not found when the pipeline was validated, so its hours are not balanced; it is in `{split}` by the hash of its id (validate again to balance it)"
                ),
            ));
        }
        out.count_in(&DRIVES, &[split], 1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::schema::TableKind;

    fn split(fr: &[(&str, f64)], overrides: &[(&str, &str)]) -> Split {
        Split {
            ports: [Port::new("output", TableKind::Selected, Arc::new(Schema::empty()))],
            fractions: fr.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
            salt: String::new(),
            overrides: overrides.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect(),
            balanced: false,
        }
    }

    #[test]
    fn draws_are_uniform_and_stable() {
        assert_eq!(draw("", "drive_000"), draw("", "drive_000"));
        assert_ne!(draw("", "drive_000"), draw("x", "drive_000"));
        let s = split(&[("train", 0.86), ("validation", 0.14)], &[]);
        let n = 10_000;
        let train = (0..n).filter(|i| s.of(&format!("drive_{i}")) == "train").count();
        assert!((train as f64 / n as f64 - 0.86).abs() < 0.015, "{train}");
    }

    #[test]
    fn overrides_win() {
        let s = split(&[("train", 1.0), ("validation", 0.0)], &[("d", "validation")]);
        assert_eq!(s.of("d"), "validation");
        assert_eq!(s.of("e"), "train");
    }

    // `watch` validated once, and a drive that arrived later was drawn by hash without a word.
    // Now watch validates again each round, and a drive a balanced split does not know is
    // reported.
    #[test]
    fn a_drive_unknown_to_a_balanced_split_is_reported() {
        let mut s = split(&[("train", 0.5), ("validation", 0.5)], &[("known", "validation")]);
        s.balanced = true;
        assert_eq!(s.drive_state("known").as_deref(), Some("split=validation"));
        assert!(s.depends_on_fleet());
        let mut op = SplitOp { schema: s.ports[0].schema.clone(), stage: s };
        let mut out = Out::new("split");
        op.on_drive_start(&DriveCtx::new(0, "known", "/x"), &mut out);
        assert!(out.issues.is_empty());
        op.on_drive_start(&DriveCtx::new(1, "late", "/x"), &mut out);
        assert_eq!(out.issues.len(), 1);
        assert!(out.issues[0].message.contains("not found when the pipeline was validated"), "{:?}", out.issues);
    }

    #[test]
    fn by_duration_balances_hours_not_drives() {
        let tmp = tempfile::tempdir().unwrap();
        // One 100 s drive and nine 10 s ones: half the hours is the long drive alone.
        let lengths = [100u32, 10, 10, 10, 10, 10, 10, 10, 10, 10];
        for (i, secs) in lengths.iter().enumerate() {
            let d = tmp.path().join(format!("d{i}"));
            std::fs::create_dir_all(&d).unwrap();
            let text = format!("(1000.000000) can0 0B4#00\n({}.000000) can0 0B4#00\n", 1000 + secs);
            std::fs::write(d.join("can.log"), text).unwrap();
        }
        let node =
            crate::config::yaml::parse("id: s\ntype: split\nby: duration\nfractions: {train: 0.5, validation: 0.5}\n")
                .unwrap()
                .unwrap();
        let drives = serde_json::json!({"path": tmp.path(), "can": ["*.log"]});
        let (split, _) = crate::config::with_test_ctx(drives, Path::new("."), |ctx| {
            let spec: SplitSpec = stage_config(&node, ctx.problems).unwrap();
            by_duration(&spec, &node, ctx)
        });
        let split = split.expect("drives measured");
        assert_eq!(split.len(), lengths.len());
        let long = &split["d0"];
        for i in 1..lengths.len() {
            assert_ne!(&split[&format!("d{i}")], long, "a short drive joined the long one: {split:?}");
        }
    }

    #[test]
    fn a_log_span_comes_from_its_first_and_last_lines() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("can.log");
        std::fs::write(&p, "(1580765471.000000) can0 0B4#00\n(1580765472.500000) can0 0B4#00\n").unwrap();
        assert_eq!(log_span_ns(&p), Some(1_500_000_000));
        let p = tmp.path().join("can.csv");
        std::fs::write(&p, "Time,Bus,MessageID,Message,MessageLength\n1.25,0,1,00,1\n3.5,0,1,00,1\n").unwrap();
        assert_eq!(log_span_ns(&p), Some(2_250_000_000));
    }
}
