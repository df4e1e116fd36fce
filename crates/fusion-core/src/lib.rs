//! Library of the pipeline.

pub mod models;
pub mod ops;
pub mod train;
