#![doc = include_str!("../README.md")]

pub mod can;
pub mod clock;
pub mod config;
pub mod drive;
pub mod engine;
pub mod infer;
pub mod labels;
pub mod offsets;
pub mod plan;
pub mod schema;
pub mod sinks;
pub mod spill;
pub mod stage;
pub mod stages;
pub mod synth;
pub mod video;
