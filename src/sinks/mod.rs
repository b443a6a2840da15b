//! Output sinks.

pub mod bench;
pub mod describe;
pub mod lerobot;
pub mod parquet;
