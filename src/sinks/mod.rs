//! Output sinks.

pub mod describe;
pub mod lerobot;
pub mod parquet;
