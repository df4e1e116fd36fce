//! Custom candle ops the models train through.
//!
//! - [`maxpool`]: floor-mode 2-D max-pool with a tested argmax backward (candle
//!   0.11.1's own `max_pool2d` backward is wrong, DESIGN.md section 6).

pub mod maxpool;

pub use maxpool::{max_pool2d, max_pool2x2, MaxPool2d};
