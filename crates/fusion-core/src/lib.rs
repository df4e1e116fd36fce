//! Library of the pipeline: everything that is not argv parsing.
//!
//! - [`data`]: the on-disk dataset format every stage reads (`docs/dataset-format.md`)
//!   and the label remap tables.
//! - [`error`]: the project's error type; every message is one line naming the file.

pub mod data;
pub mod error;

pub use error::{Error, Result};
