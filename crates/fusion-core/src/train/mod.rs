//! Training primitives shared by the stages: optimiser, checkpoints, losses and
//! sensor-failure injection.
//!
//! - [`adamw`]: AdamW with saveable / restorable state (matches candle-nn's).
//! - [`checkpoint`]: atomic checkpoints (weights, optimiser, epoch, best loss,
//!   RNG state, JSON metadata) and strict weight files.
//! - [`loss`]: Huber (delta 1) and per-pixel cross-entropy.
//! - [`failure`]: the paper's sensor-failure injection.
//! - [`io`]: safetensors with metadata, written atomically.

pub mod adamw;
pub mod checkpoint;
pub mod error;
pub mod failure;
pub mod io;
pub mod loss;

pub use adamw::{AdamW, AdamWConfig, AdamWState};
pub use checkpoint::{
    load_checkpoint, load_weights_strict, save_checkpoint, save_weights, Checkpoint, TrainingState,
};
pub use error::TrainError;
pub use failure::{FailureConfig, FailureInjector, RgbFailureKind, SensorCondition};
pub use loss::{huber, pixel_cross_entropy};
