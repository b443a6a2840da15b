//! `parquet_sink`: writes its input as a Hive-partitioned Parquet table (see [`crate::sinks::parquet`]).

use serde::Deserialize;

use super::StageSpec;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};

/// `parquet_sink` configuration.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SinkSpec {
    /// Table (folder) name under the pipeline's output.
    pub table: String,
    /// Rows per file.
    #[serde(default = "default_max_rows")]
    pub max_rows_per_file: usize,
    /// Rows per row group.
    #[serde(default = "default_row_group")]
    pub row_group_rows: usize,
    /// zstd compression level (1 to 22).
    #[serde(default = "default_level")]
    pub zstd_level: i32,
}

fn default_max_rows() -> usize {
    4_000_000
}
fn default_row_group() -> usize {
    1 << 20
}
fn default_level() -> i32 {
    3
}

pub(crate) fn parse(node: &Node, ctx: &mut Ctx<'_>, _up: Option<&StageSpec>) -> Option<StageSpec> {
    let spec: SinkSpec = stage_config(node, ctx.problems)?;
    let pos = |k: &str| node.get(k).map_or(node.pos, |(_, v)| v.pos);
    let mut ok = true;
    if spec.table.is_empty() || spec.table.starts_with(['.', '_']) || spec.table.contains(['/', '\\']) {
        ctx.problems.at(
            pos("table"),
            format!("table name `{}` must be a plain folder name not starting with `.` or `_`", spec.table),
        );
        ok = false;
    }
    if spec.table == "quarantine" {
        ctx.problems.at(pos("table"), "table `quarantine` is reserved for the run's bad-input report");
        ok = false;
    }
    if spec.max_rows_per_file == 0 || spec.row_group_rows == 0 {
        ctx.problems.at(node.pos, "`max_rows_per_file` and `row_group_rows` must be at least 1");
        ok = false;
    }
    if !(1..=22).contains(&spec.zstd_level) {
        ctx.problems.at(pos("zstd_level"), format!("`zstd_level` {} is outside 1..=22", spec.zstd_level));
        ok = false;
    }
    ok.then_some(StageSpec::ParquetSink(spec))
}
