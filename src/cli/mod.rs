//! The commands besides `run` and `validate`, as library code the binary (`src/main.rs`) calls:
//! each is one module, and none of the library outside this folder imports them.
//!
//! - [`inspect`]: `dashflow inspect`, what a file, a drive or a fleet holds;
//! - [`forecast`]: `dashflow plan`, a dry run with estimates for the fleet;
//! - [`align`]: `dashflow align`, every drive's camera-to-CAN offset without the dataset;
//! - [`watch`]: `dashflow watch`, runs again as drives arrive in a folder;
//! - [`pipeline_schema`]: `dashflow pipeline-schema --markdown`, the reference of every stage
//!   kind and key.

pub mod align;
pub mod forecast;
pub mod inspect;
pub mod pipeline_schema;
pub mod watch;
