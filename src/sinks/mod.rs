//! Output sinks.

pub mod bench;
pub mod describe;
pub mod event_report;
pub mod lerobot;
pub mod parquet;
