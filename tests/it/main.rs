//! Integration tests: one binary, one module per concern.

mod alignment;
mod common;
mod config_errors;
mod damage;
mod dataset;
mod dbc;
mod decode_oracle;
mod events;
mod fuzz;
mod incremental;
mod infer;
mod reference;
mod run;
mod store;
mod synth;
mod train;
mod ux;
mod video;
mod walkthrough;
