//! Library of the pipeline.

pub mod ops;
pub mod train;
