//! `can_read`: streams each drive's CAN logs (strym CSV or candump) as batches of raw frames.

use std::path::Path;
use std::sync::Arc;

use arrow::record_batch::RecordBatch;
use serde::Deserialize;

use super::StageSpec;
use crate::can::reader::{LogFormat, LogReader, ReadError};
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::engine::Item;
use crate::engine::operators::{FileSource, Opener, issue};

/// `can_read` configuration.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanReadSpec {
    /// Globs of the CAN logs in a drive folder (default: the `drives.can` globs).
    #[serde(default)]
    pub files: Vec<String>,
    /// Log format, or `auto` to detect per file.
    #[serde(default = "auto")]
    pub format: LogFormat,
    /// Frames per batch.
    #[serde(default = "default_batch_rows")]
    pub batch_rows: usize,
}

fn auto() -> LogFormat {
    LogFormat::Auto
}
/// Frames per batch: small enough that a batch and its decoded values stay in cache (measured
/// with `dashflow bench-decode`: 16k frames beat 4k and 128k).
pub const DEFAULT_BATCH_ROWS: usize = 1 << 14;

fn default_batch_rows() -> usize {
    DEFAULT_BATCH_ROWS
}

pub(crate) fn parse(node: &Node, ctx: &mut Ctx<'_>, _up: Option<&StageSpec>) -> Option<StageSpec> {
    let spec: CanReadSpec = stage_config(node, ctx.problems)?;
    let mut ok = true;
    for g in &spec.files {
        if let Err(e) = globset::Glob::new(g) {
            ctx.problems.at(node.get("files").map_or(node.pos, |(k, _)| k.pos), format!("bad glob `{g}`: {e}"));
            ok = false;
        }
    }
    if spec.batch_rows == 0 {
        ctx.problems.at(node.get("batch_rows").map_or(node.pos, |(_, v)| v.pos), "`batch_rows` must be at least 1");
        ok = false;
    }
    ok.then_some(StageSpec::CanRead(spec))
}

impl CanReadSpec {
    /// The globs to use given the pipeline's drive defaults.
    pub fn globs<'a>(&'a self, defaults: &'a [String]) -> &'a [String] {
        super::globs_or(&self.files, defaults)
    }
}

/// A CAN log being read.
struct CanFile {
    reader: LogReader,
    error: Option<ReadError>,
}

impl FileSource for CanFile {
    fn next_batch(&mut self) -> Option<RecordBatch> {
        match self.reader.next_batch() {
            Ok(b) => b,
            Err(e) => {
                self.error = Some(e);
                None
            }
        }
    }

    fn finish(self: Box<Self>, drive: &Arc<str>, stage: &str) -> Vec<Item> {
        let rep = self.reader.report();
        let path = self.reader.path();
        let mut items = vec![Item::Stat("frames".into(), rep.frames as i64), Item::Stat("files/can_logs".into(), 1)];
        if rep.bad_lines > 0 {
            items.push(Item::Stat("bad_lines".into(), rep.bad_lines as i64));
            items.push(issue(drive, Some(path), stage, "malformed_lines", rep.bad_summary(), Some(rep.bad_lines)));
        }
        if let Some(e) = self.error {
            items.push(issue(drive, Some(path), stage, e.code(), format!("{e} (frames before it are kept)"), None));
        }
        items
    }
}

impl CanReadSpec {
    /// Opens each CAN log of a drive.
    pub fn opener(&self) -> Opener {
        let (format, batch_rows) = (self.format, self.batch_rows);
        Box::new(move |path: &Path| match LogReader::open(path, format, batch_rows) {
            Ok(reader) => Ok(Box::new(CanFile { reader, error: None }) as Box<dyn FileSource>),
            Err(e) => Err((e.code(), e.to_string())),
        })
    }
}
