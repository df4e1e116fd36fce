//! Library of the pipeline.

pub mod bench;
pub mod models;
pub mod ops;
pub mod train;
