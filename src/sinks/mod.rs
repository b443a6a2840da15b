//! Output sinks.

pub mod describe;
pub mod parquet;
