//! Library of the pipeline.
