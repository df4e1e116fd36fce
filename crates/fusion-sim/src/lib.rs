//! Built-in driving simulator: procedural town roads, a car-mounted
//! RGB / depth / semantic camera, a kinematic car and an expert driver.
//!
//! It stands in for CARLA where CARLA cannot run, and emulates CARLA's
//! conventions (coordinates, weather ids, semantic tags, depth range) so that
//! everything downstream reads one data format.

pub mod camera;
pub mod carla;
pub mod frame;
pub mod rng;

pub use camera::{CameraSpec, Mount};
pub use carla::{SceneClass, TagSet, Weather};
pub use frame::{Frame, MAX_DEPTH_M};
pub use rng::Rng;
