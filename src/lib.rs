#![doc = include_str!("../README.md")]

pub mod can;
pub mod config;
pub mod drive;
pub mod engine;
pub mod labels;
pub mod plan;
pub mod schema;
pub mod sinks;
pub mod stage;
pub mod stages;
pub mod synth;
pub mod video;
