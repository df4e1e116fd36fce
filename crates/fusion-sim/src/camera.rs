//! The car-mounted camera: intrinsics and mount pose, in CARLA's conventions.
//!
//! Coordinates follow CARLA (Unreal): x forward, y right, z up, metres; yaw
//! grows clockwise seen from above, so a positive yaw rate is a right turn.
//! The mount position is relative to the vehicle's centre at ground level.
//! Pitch is negative when the camera looks down.

use serde::{Deserialize, Serialize};

/// Mount of the camera on the car, relative to the vehicle centre at ground level.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mount {
    /// Forward of the vehicle centre, metres.
    pub x: f32,
    /// Right of the vehicle centre, metres.
    pub y: f32,
    /// Above the ground, metres.
    pub z: f32,
    /// Degrees, negative looks down.
    pub pitch_deg: f32,
    pub yaw_deg: f32,
    pub roll_deg: f32,
}

/// Pinhole camera: image size, horizontal field of view and mount.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view, degrees (CARLA's `fov`).
    pub fov_deg: f32,
    pub mount: Mount,
}

impl Default for CameraSpec {
    /// 128x128, FOV 90, 2.0 m ahead of the centre at 1.4 m height, pitched 15
    /// degrees down: the mount of CARLA 0.8's driving benchmarks.
    fn default() -> Self {
        CameraSpec {
            width: 128,
            height: 128,
            fov_deg: 90.0,
            mount: Mount {
                x: 2.0,
                y: 0.0,
                z: 1.4,
                pitch_deg: -15.0,
                yaw_deg: 0.0,
                roll_deg: 0.0,
            },
        }
    }
}

impl CameraSpec {
    /// Focal length in pixels (square pixels: the same for both axes).
    pub fn focal_px(&self) -> f32 {
        self.width as f32 / 2.0 / (self.fov_deg.to_radians() / 2.0).tan()
    }

    /// Direction of the ray through the centre of pixel (`col`, `row`), in the
    /// camera frame (forward, right, down), scaled so that its forward
    /// component is 1: a hit at parameter `t` is at depth `t`.
    pub fn ray_camera(&self, col: u32, row: u32) -> [f32; 3] {
        let f = self.focal_px();
        let u = (col as f32 + 0.5 - self.width as f32 / 2.0) / f;
        let v = (row as f32 + 0.5 - self.height as f32 / 2.0) / f;
        [1.0, u, v]
    }

    /// Depth (camera z, metres) at which the ray through pixel centre
    /// (`col`, `row`) meets flat ground at height 0, or `None` if it points
    /// at or above the horizon. Ignores roll; uses mount height and pitch.
    pub fn ground_depth(&self, col: u32, row: u32) -> Option<f32> {
        let [_, _, down] = self.ray_camera(col, row);
        let pitch = self.mount.pitch_deg.to_radians();
        // World-up component of the camera ray (forward, right, down) for a
        // camera pitched by `pitch` (negative = down).
        let up = pitch.sin() - down * pitch.cos();
        (up < 0.0).then(|| self.mount.z / -up)
    }
}
