//! `select`: keeps some columns of its input, in the order given, optionally renamed.
//!
//! ```yaml
//! - id: speeds
//!   type: select
//!   input: decode.kinematics
//!   columns: [time, speed_kmh]        # kept, in this order (default: all)
//!   rename: { speed_kmh: speed }      # old name -> new name
//! ```

use std::collections::HashMap;
use std::sync::Arc;

use arrow::datatypes::{Field, Schema, SchemaRef};
use arrow::record_batch::RecordBatch;
use serde::Deserialize;

use super::StageKind;
use crate::config::de::{list, suggest};
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::domain::schema::TableKind;
use crate::stage::{DriveCtx, InputSlot, Instance, Issue, Operator, Out, Port, Reason, Stage, WorkerCtx};

/// The registry entry.
pub const KIND: StageKind =
    StageKind { name: "select", inputs: &[InputSlot::ANY], parse, keys: super::keys_of::<SelectSpec>, counters: &[] };

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct SelectSpec {
    /// Columns kept, in this order (default: all).
    #[serde(default)]
    columns: Option<Vec<String>>,
    /// Old name to new name.
    #[serde(default)]
    rename: HashMap<String, String>,
}

fn parse(node: &Node, ctx: &mut Ctx<'_>, inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: SelectSpec = stage_config(node, ctx.problems)?;
    // Without a valid input there is no schema to check the names against; the input's
    // problem is reported already.
    let input = inputs.first()?;
    let names: Vec<&str> = input.schema.fields().iter().map(|f| f.name().as_str()).collect();
    let mut ok = true;
    let mut missing = |name: &str, key: &str, ok: &mut bool| {
        if !names.contains(&name) {
            let hint = match suggest(name, names.iter().copied()) {
                Some(s) => format!(", did you mean `{s}`?"),
                None => format!("; it has {}", list(&names)),
            };
            ctx.problems.at(super::pos_of(node, key), format!("input `{}` has no column `{name}`{hint}", input.name));
            *ok = false;
        }
    };
    let kept: Vec<String> = spec.columns.clone().unwrap_or_else(|| names.iter().map(|s| s.to_string()).collect());
    for c in &kept {
        missing(c, "columns", &mut ok);
    }
    for old in spec.rename.keys() {
        missing(old, "rename", &mut ok);
    }
    if !ok {
        return None;
    }
    let schema = input.schema.clone();
    let indices: Vec<usize> = kept.iter().map(|c| schema.index_of(c).expect("checked")).collect();
    let fields: Vec<Field> = indices
        .iter()
        .map(|&i| {
            let f = schema.field(i);
            match spec.rename.get(f.name()) {
                Some(new) => f.clone().with_name(new),
                None => f.clone(),
            }
        })
        .collect();
    let mut seen = std::collections::HashSet::new();
    for f in &fields {
        if !seen.insert(f.name().clone()) {
            ctx.problems.at(node.pos, format!("column `{}` would appear twice in the output", f.name()));
            return None;
        }
    }
    let out = Arc::new(Schema::new_with_metadata(fields, schema.metadata().clone()));
    // Every column kept under its own name: the table is still what the input produced.
    let same = spec.rename.is_empty() && indices.len() == names.len();
    let table = if same { input.table } else { TableKind::Selected };
    Some(Arc::new(Select { indices, ports: [Port { name: "output".into(), table, schema: out }] }))
}

/// The validated stage.
#[derive(Debug)]
pub struct Select {
    indices: Vec<usize>,
    ports: [Port; 1],
}

impl Stage for Select {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(SelectOp { indices: self.indices.clone(), schema: self.ports[0].schema.clone() }))
    }
}

struct SelectOp {
    indices: Vec<usize>,
    schema: SchemaRef,
}

impl Operator for SelectOp {
    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, out: &mut Out) {
        let cols = self.indices.iter().map(|&i| batch.column(i).clone()).collect();
        match RecordBatch::try_new(self.schema.clone(), cols) {
            Ok(b) => out.batch(0, b),
            Err(e) => {
                out.issue(Issue::new(drive, Reason::StageFailed, format!("a batch does not fit the schema: {e}")))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::harness::Harness;
    use arrow::array::{ArrayRef, Int64Array, StringArray};

    fn port() -> Port {
        let schema = Arc::new(Schema::new(vec![
            Field::new("a", arrow::datatypes::DataType::Int64, false),
            Field::new("b", arrow::datatypes::DataType::Utf8, true),
            Field::new("c", arrow::datatypes::DataType::Int64, false),
        ]));
        Port::new("frames", TableKind::LabelledFrames, schema)
    }

    fn build(yaml: &str) -> Result<Arc<dyn Stage>, Vec<String>> {
        let node = crate::config::yaml::parse(yaml).unwrap().unwrap();
        let p = port();
        let (built, problems) =
            crate::config::with_test_ctx(serde_json::json!({"path": "."}), std::path::Path::new("."), |ctx| {
                parse(&node, ctx, &[&p])
            });
        built.ok_or(problems)
    }

    #[test]
    fn keeps_and_renames_columns_in_order() {
        let stage = build("id: s\ntype: select\ncolumns: [c, a]\nrename: {a: first}\n").unwrap();
        let names: Vec<&str> = stage.outputs()[0].schema.fields().iter().map(|f| f.name().as_str()).collect();
        assert_eq!(names, vec!["c", "first"]);
        assert_eq!(stage.outputs()[0].table, TableKind::Selected);
        let batch = RecordBatch::try_new(
            port().schema,
            vec![
                Arc::new(Int64Array::from(vec![1, 2])) as ArrayRef,
                Arc::new(StringArray::from(vec!["x", "y"])),
                Arc::new(Int64Array::from(vec![10, 20])),
            ],
        )
        .unwrap();
        let out = Harness::new(stage.as_ref()).drive(&DriveCtx::new(0, "d", "."), &[(0, batch)]);
        let b = &out.batches[0].1;
        assert_eq!(
            arrow::util::pretty::pretty_format_batches(std::slice::from_ref(b)).unwrap().to_string(),
            "\
+----+-------+
| c  | first |
+----+-------+
| 10 | 1     |
| 20 | 2     |
+----+-------+"
        );
    }

    #[test]
    fn unknown_columns_are_refused_with_a_suggestion() {
        let errs = build("id: s\ntype: select\ncolumns: [a, bb]\nrename: {zz: q}\n").unwrap_err();
        assert_eq!(
            errs,
            vec![
                "input `frames` has no column `bb`, did you mean `b`?".to_string(),
                "input `frames` has no column `zz`; it has `a`, `b`, `c`".to_string(),
            ]
        );
    }

    #[test]
    fn all_columns_unrenamed_keep_the_table_kind() {
        let stage = build("id: s\ntype: select\n").unwrap();
        assert_eq!(stage.outputs()[0].table, TableKind::LabelledFrames);
    }
}
