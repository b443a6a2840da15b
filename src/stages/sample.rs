//! `sample`: keeps every n-th row of each drive (every 5th frame of a 25 fps table for 5 fps
//! frames, a tenth of a fleet's frames for a quick look), counted across batches, files and
//! workers' batch boundaries: a drive's output does not depend on how its rows were batched.
//!
//! ```yaml
//! - id: every_fifth
//!   type: sample
//!   input: frames
//!   every: 5                    # keep one row in 5
//!   offset: 0                   # which one: the first (default), ..., every - 1
//! ```
//!
//! The rows left out are counted in the run summary (`filtered: <stage>: N rows left out`), so
//! what is not passed on is never silent.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{BooleanArray, RecordBatch};
use serde::Deserialize;

use super::StageKind;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::stage::{DriveCtx, InputSlot, Instance, Operator, Out, Port, Report, Stage, StageCounts, WorkerCtx};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "sample",
    inputs: &[InputSlot::ANY],
    parse,
    keys: super::keys_of::<SampleSpec>,
    counters: &[&super::FILTERED],
};

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct SampleSpec {
    /// Keep one row in this many (1 keeps every row).
    every: u64,
    /// Which row of each `every` is kept: 0 (the first of a drive) to `every - 1`.
    #[serde(default)]
    offset: u64,
}

fn parse(node: &Node, ctx: &mut Ctx<'_>, inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: SampleSpec = stage_config(node, ctx.problems)?;
    let input = inputs.first()?;
    if spec.every == 0 {
        ctx.problems.at(super::pos_of(node, "every"), "`every` must be at least 1");
        return None;
    }
    if spec.offset >= spec.every {
        let at = super::pos_of(node, "offset");
        ctx.problems.at(at, format!("`offset` {} must be below `every` {}", spec.offset, spec.every));
        return None;
    }
    Some(Arc::new(Sample { spec, ports: [Port::new("frames", input.table, input.schema.clone())] }))
}

/// The validated stage.
#[derive(Debug, Clone)]
pub struct Sample {
    spec: SampleSpec,
    ports: [Port; 1],
}

impl Stage for Sample {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn report(&self, c: &StageCounts<'_>) -> Report {
        super::filtered_report(c)
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(SampleOp { stage: self.clone(), seen: HashMap::new() }))
    }
}

/// Per drive, the rows seen so far.
struct SampleOp {
    stage: Sample,
    seen: HashMap<u64, u64>,
}

impl Operator for SampleOp {
    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, out: &mut Out) {
        let n = batch.num_rows() as u64;
        let seen = self.seen.entry(drive.seq).or_default();
        let (every, offset) = (self.stage.spec.every, self.stage.spec.offset);
        let keep: BooleanArray = (*seen..*seen + n).map(|i| Some(i % every == offset)).collect();
        *seen += n;
        super::pass_kept(drive, batch, &keep, out);
    }

    fn on_drive_end(&mut self, drive: &DriveCtx, _out: &mut Out) {
        self.seen.remove(&drive.seq);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::schema::TableKind;
    use crate::stage::harness::{Harness, stat};
    use arrow::array::{AsArray, UInt32Array};
    use arrow::datatypes::{DataType, Field, Schema};

    fn rows(from: u32, to: u32) -> RecordBatch {
        let schema = Arc::new(Schema::new(vec![Field::new("n", DataType::UInt32, false)]));
        RecordBatch::try_new(schema, vec![Arc::new(UInt32Array::from_iter_values(from..to))]).unwrap()
    }

    fn sample(every: u64, offset: u64) -> Sample {
        Sample {
            spec: SampleSpec { every, offset },
            ports: [Port::new("frames", TableKind::VideoFrames, rows(0, 0).schema())],
        }
    }

    fn kept(out: &Out) -> Vec<u32> {
        out.batches
            .iter()
            .flat_map(|(_, b)| b.column(0).as_primitive::<arrow::datatypes::UInt32Type>().values().to_vec())
            .collect()
    }

    #[test]
    fn keeps_every_nth_row_of_a_drive_across_batches_and_counts_the_rest() {
        let drive = DriveCtx::new(0, "d", ".");
        // 0..12 in batches of 5, 4 and 3: the same rows as in one batch.
        let split = [(0, rows(0, 5)), (0, rows(5, 9)), (0, rows(9, 12))];
        let out = Harness::new(&sample(5, 1)).drive(&drive, &split);
        assert_eq!(kept(&out), [1, 6, 11]);
        assert_eq!(stat(&out, &crate::stages::FILTERED), 9);
        let whole = Harness::new(&sample(5, 1)).drive(&drive, &[(0, rows(0, 12))]);
        assert_eq!(kept(&whole), kept(&out));
        // Every row with `every: 1`, nothing counted.
        let all = Harness::new(&sample(1, 0)).drive(&drive, &[(0, rows(0, 4))]);
        assert_eq!(kept(&all), [0, 1, 2, 3]);
        assert_eq!(stat(&all, &crate::stages::FILTERED), 0);
    }

    #[test]
    fn every_drive_counts_from_its_first_row() {
        let mut h = Harness::new(&sample(3, 0));
        let a = h.drive(&DriveCtx::new(0, "a", "."), &[(0, rows(0, 4))]);
        let b = h.drive(&DriveCtx::new(1, "b", "."), &[(0, rows(100, 104))]);
        assert_eq!((kept(&a), kept(&b)), (vec![0, 3], vec![100, 103]));
    }

    #[test]
    fn bad_settings_are_refused_with_their_key() {
        let parse_with = |yaml: &str| {
            let node = crate::config::yaml::parse(yaml).unwrap().unwrap();
            let port = Port::new("frames", TableKind::VideoFrames, rows(0, 0).schema());
            let dir = std::env::temp_dir();
            let (stage, problems) =
                crate::config::with_test_ctx(serde_json::json!({"path": "."}), &dir, |ctx| parse(&node, ctx, &[&port]));
            (stage.map(|s| s.outputs()[0].table), problems.join("\n"))
        };
        assert_eq!(parse_with("id: s\ntype: sample\nevery: 5\n").0, Some(TableKind::VideoFrames));
        assert!(parse_with("id: s\ntype: sample\nevery: 0\n").1.contains("`every` must be at least 1"));
        assert!(
            parse_with("id: s\ntype: sample\nevery: 2\noffset: 2\n").1.contains("`offset` 2 must be below `every` 2")
        );
        assert!(parse_with("id: s\ntype: sample\nevry: 2\n").1.contains("did you mean `every`"));
    }
}
