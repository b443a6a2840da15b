#![doc = include_str!("../README.md")]

// The map of these modules is docs/ARCHITECTURE.md ("Where things are"); a test fails when a
// module here is missing from it.
pub mod can;
pub mod cli;
pub mod config;
pub mod domain;
pub mod engine;
pub mod infer;
pub mod plan;
pub mod plots;
pub mod run;
pub mod sinks;
pub mod stage;
pub mod stages;
pub mod synth;
pub mod video;

/// docs/RUNNING.md's examples, doctested like the README.
#[cfg(doctest)]
#[doc = include_str!("../docs/RUNNING.md")]
pub struct RunningDoc;
