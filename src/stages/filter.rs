//! `filter`: keeps the rows whose column holds one of the listed values (the validation clips of
//! a benchmark run, one camera's frames), everything else passed on as it is.
//!
//! ```yaml
//! - id: validation
//!   type: filter
//!   input: clip.frames
//!   column: split               # a string column
//!   values: [validation]        # rows with another value (or none) are left out
//! ```
//!
//! The rows left out are counted in the run summary (`filtered: <stage>: N rows left out`, and
//! `filtered` in its JSON), so what is not passed on is never silent.

use std::sync::Arc;

use arrow::array::{Array, AsArray, BooleanArray, RecordBatch};
use arrow::datatypes::DataType;
use serde::Deserialize;

use super::StageKind;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::stage::{DriveCtx, InputSlot, Instance, Operator, Out, Port, Report, Stage, StageCounts, WorkerCtx};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "filter",
    inputs: &[InputSlot::ANY],
    parse,
    keys: super::keys_of::<FilterSpec>,
    counters: &[&super::FILTERED],
};

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct FilterSpec {
    /// A string column.
    column: String,
    /// Rows with one of these values are kept; the others (and nulls) are left out and counted.
    values: Vec<String>,
}

fn parse(node: &Node, ctx: &mut Ctx<'_>, inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: FilterSpec = stage_config(node, ctx.problems)?;
    let input = inputs.first()?;
    match input.schema.field_with_name(&spec.column).map(|f| f.data_type().clone()) {
        Ok(DataType::Utf8) => {}
        Ok(t) => {
            ctx.problems.at(super::pos_of(node, "column"), format!("column `{}` is {t}, not a string", spec.column));
            return None;
        }
        Err(_) => {
            let names: Vec<&str> = input.schema.fields().iter().map(|f| f.name().as_str()).collect();
            let hint = match crate::config::de::suggest(&spec.column, names.iter().copied()) {
                Some(s) => format!(", did you mean `{s}`?"),
                None => format!("; it has {}", crate::config::de::list(&names)),
            };
            ctx.problems.at(
                super::pos_of(node, "column"),
                format!("input `{}` has no column `{}`{hint}", input.name, spec.column),
            );
            return None;
        }
    }
    if spec.values.is_empty() {
        ctx.problems.at(super::pos_of(node, "values"), "`values` lists nothing to keep");
        return None;
    }
    Some(Arc::new(Filter { spec, ports: [Port::new("frames", input.table, input.schema.clone())] }))
}

/// The validated stage.
#[derive(Debug, Clone)]
pub struct Filter {
    spec: FilterSpec,
    ports: [Port; 1],
}

impl Stage for Filter {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn report(&self, c: &StageCounts<'_>) -> Report {
        super::filtered_report(c)
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(self.clone()))
    }
}

impl Operator for Filter {
    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, out: &mut Out) {
        if batch.num_rows() == 0 {
            return;
        }
        let col = batch.column_by_name(&self.spec.column).expect("validated").as_string::<i32>();
        let keep: BooleanArray = (0..col.len())
            .map(|i| Some(col.is_valid(i) && self.spec.values.iter().any(|v| v == col.value(i))))
            .collect();
        super::pass_kept(drive, batch, &keep, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::schema::TableKind;
    use crate::stage::harness::{Harness, stat};
    use arrow::array::{StringArray, UInt32Array};
    use arrow::datatypes::{Field, Schema};

    #[test]
    fn keeps_the_listed_values_and_counts_the_rest() {
        let schema = Arc::new(Schema::new(vec![
            Field::new("split", DataType::Utf8, true),
            Field::new("n", DataType::UInt32, false),
        ]));
        let f = Filter {
            spec: FilterSpec { column: "split".into(), values: vec!["validation".into()] },
            ports: [Port::new("frames", TableKind::Selected, schema.clone())],
        };
        let b = RecordBatch::try_new(
            schema,
            vec![
                Arc::new(StringArray::from(vec![Some("train"), Some("validation"), None, Some("validation")])),
                Arc::new(UInt32Array::from(vec![0, 1, 2, 3])),
            ],
        )
        .unwrap();
        let out = Harness::new(&f).drive(&DriveCtx::new(0, "d", "/x"), &[(0, b.clone()), (0, b.slice(0, 1))]);
        assert_eq!(out.batches.len(), 1, "a batch with nothing kept is not sent");
        let n: Vec<u32> = out.batches[0].1.column(1).as_primitive::<arrow::datatypes::UInt32Type>().values().to_vec();
        assert_eq!(n, [1, 3]);
        assert_eq!(stat(&out, &crate::stages::FILTERED), 3);
    }
}
