//! Output sinks.

pub mod parquet;
