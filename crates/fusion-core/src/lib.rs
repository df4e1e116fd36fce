//! Library of the pipeline.

pub mod ops;
