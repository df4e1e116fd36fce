//! The training stages, one per binary: `run(config path, options) -> outcome`.
//!
//! - [`seg`]: `seg-train`, the segmentation encoder-decoder.
//! - [`depth`]: `depth-train`, the depth control net.
//! - [`fusion`]: `fusion-train`, a fusion head over the frozen producers.
//! - [`run_dir`]: the run folder every stage writes, and the options of a run.

pub mod depth;
pub mod fusion;
pub mod run_dir;
pub mod seg;

pub use run_dir::RunOptions;
