//! What a run needs beside the dataflow engine itself (`crate::engine`, the only timely code):
//! plain modules the engine, the stages and the sinks share.
//!
//! - [`drive`]: the fleet's drives (discovery per layout, partition values, the drive tasks);
//! - [`commit`]: the commit protocol (output lock, temporary names, atomic swaps);
//! - [`delta`]: Delta Lake tables (the commit protocol where nothing can be renamed);
//! - [`manifest`]: the manifest of an incremental run (what each drive was made from);
//! - [`progress`]: the progress line and the run's summary numbers;
//! - [`memory`]: giving freed memory back to the system (the crate's only unsafe code);
//! - [`spill`]: a drive's rows held on disk until its end;
//! - [`worker`]: what a stage instance knows of its worker: the cores, the stop flag.

pub mod commit;
pub mod delta;
pub mod drive;
pub mod manifest;
pub mod memory;
pub mod progress;
pub mod spill;
pub mod store;
pub mod worker;
