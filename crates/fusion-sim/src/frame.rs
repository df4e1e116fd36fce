//! One rendered camera frame: RGB, depth and semantics from the same rays.

use crate::carla::{SceneClass, TagSet};

/// Depth reported for rays that hit nothing (sky), as CARLA's depth camera: its far plane.
pub const MAX_DEPTH_M: f32 = 1000.0;

/// RGB, depth and semantics of one camera image, row-major, top row first.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// `height * width * 3` bytes, sRGB.
    pub rgb: Vec<u8>,
    /// `height * width` camera-forward distances (the z of the camera frame), metres,
    /// at most [`MAX_DEPTH_M`].
    pub depth_m: Vec<f32>,
    /// `height * width` scene classes.
    pub class: Vec<SceneClass>,
}

impl Frame {
    pub fn new(width: u32, height: u32) -> Frame {
        let n = (width * height) as usize;
        Frame {
            width,
            height,
            rgb: vec![0; n * 3],
            depth_m: vec![MAX_DEPTH_M; n],
            class: vec![SceneClass::Sky; n],
        }
    }

    /// Semantic tag ids in the numbering `tags`, one per pixel.
    pub fn tags(&self, tags: TagSet) -> Vec<u8> {
        self.class.iter().map(|c| c.tag(tags)).collect()
    }
}
