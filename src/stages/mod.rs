//! The stage registry: every stage kind a pipeline can declare, how its configuration is read
//! and validated, and the output ports it offers to later stages.

pub mod can_decode;
pub mod can_read;
pub mod parquet_sink;
pub mod video_decode;

use crate::config::Ctx;
use crate::config::yaml::Node;

/// A named output of a stage and the table (schema in `schemas/`) it carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Port {
    /// Port name, used as `stage.port` in `input:`.
    pub name: &'static str,
    /// Table kind, which names its schema file.
    pub table: &'static str,
}

/// How a stage kind is read from a pipeline file.
pub struct StageKind {
    /// The `type:` name.
    pub name: &'static str,
    /// Whether it reads another stage (otherwise it reads the drives).
    pub takes_input: bool,
    /// Tables it can read, or `None` for any.
    pub accepts: Option<&'static [&'static str]>,
    /// Parses and validates the stage's keys; records problems and returns `None` on failure.
    pub parse: fn(&Node, &mut Ctx<'_>, Option<&StageSpec>) -> Option<StageSpec>,
}

/// The validated configuration of one stage.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub enum StageSpec {
    /// Reads CAN logs.
    CanRead(can_read::CanReadSpec),
    /// Decodes CAN frames through a DBC.
    CanDecode(Box<can_decode::CanDecodeSpec>),
    /// Writes a Parquet dataset.
    ParquetSink(parquet_sink::SinkSpec),
    /// Decodes video files into frames.
    VideoDecode(video_decode::VideoDecodeSpec),
}

impl StageSpec {
    /// The stage's output ports; the first is the default.
    pub fn ports(&self) -> Vec<Port> {
        match self {
            StageSpec::CanRead(_) => vec![Port { name: "frames", table: "can_frames" }],
            StageSpec::CanDecode(d) => {
                let mut p = vec![Port { name: "signals", table: "can_signals" }];
                if d.kinematics.is_some() {
                    p.push(Port { name: "kinematics", table: "kinematics" });
                }
                p
            }
            StageSpec::ParquetSink(_) => Vec::new(),
            StageSpec::VideoDecode(v) if v.encoding != crate::video::Encoding::Tensor => {
                vec![Port { name: "frames", table: "video_frames_encoded" }]
            }
            StageSpec::VideoDecode(_) => vec![Port { name: "frames", table: "video_frames" }],
        }
    }

    /// Whether the stage writes output.
    pub fn is_sink(&self) -> bool {
        matches!(self, StageSpec::ParquetSink(_))
    }
}

/// A source stage's own file globs, or the pipeline's `drives` defaults when it gives none.
pub fn globs_or<'a>(own: &'a [String], defaults: &'a [String]) -> &'a [String] {
    if own.is_empty() { defaults } else { own }
}

/// Every stage kind, in the order `dashflow validate` lists them.
pub fn registry() -> &'static [StageKind] {
    static KINDS: [StageKind; 4] = [
        StageKind { name: "can_read", takes_input: false, accepts: None, parse: can_read::parse },
        StageKind { name: "video_decode", takes_input: false, accepts: None, parse: video_decode::parse },
        StageKind { name: "can_decode", takes_input: true, accepts: Some(&["can_frames"]), parse: can_decode::parse },
        StageKind { name: "parquet_sink", takes_input: true, accepts: None, parse: parquet_sink::parse },
    ];
    &KINDS
}

/// Names of all stage kinds.
pub fn kind_names() -> Vec<&'static str> {
    registry().iter().map(|k| k.name).collect()
}
