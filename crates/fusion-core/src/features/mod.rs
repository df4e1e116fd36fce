//! Features of the frozen producers, the layer between training and the
//! fusion head: the producers loaded read-only from their stages' weight
//! files, and what they compute on a dataset, computed once.
//!
//! - [`frozen`]: loading a frozen producer from another stage's weight file.
//! - [`cache`]: the frozen producers' features of a dataset, computed once.
//! - [`bank`]: their outputs for clean, blank and corrupted inputs, with the
//!   health probes (issue 13).
//! - [`injection`]: from a drawn sensor condition to the bank rows a head sees.
//! - [`store`]: a bank kept on disk beside the decoded cache, computed once per
//!   (dataset, producers, corruptions).

pub mod bank;
pub mod cache;
pub mod frozen;
pub mod injection;
pub mod store;

pub use cache::{extract_features, FeatureCache, Row};
