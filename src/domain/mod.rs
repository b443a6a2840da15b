//! The domain of the paper, free of the engine and of I/O: what the labels are and how they are
//! taken, the camera clock, driving events and the expressions their rules are written in, the
//! paper's scores, dataset statistics, and the tables' schemas and contracts.
//!
//! - [`labels`]: the five attributes, their series, interpolation and gaps;
//! - [`clock`]: a drive's camera-to-CAN offset from its data;
//! - [`expr`]: rule expressions (parsed by sqlparser, evaluated with arrow's kernels);
//! - [`events`]: driving events found by rules on a regular grid;
//! - [`metrics`]: the paper's scores;
//! - [`stats`]: dataset statistics as parts that add up over drives;
//! - [`schema`]: every table's schema and its contract file in `schemas/`.

pub mod clock;
pub mod events;
pub mod expr;
pub mod labels;
pub mod metrics;
pub mod schema;
pub mod stats;
