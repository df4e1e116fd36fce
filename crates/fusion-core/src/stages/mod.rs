//! The pipeline's stages, one function each; the binaries are thin wrappers.

pub mod datagen;
