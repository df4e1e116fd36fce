//! The static scene beside the road: buildings, walls, fences, trees, street
//! lamps and signs, placed procedurally along a [`Track`].
//!
//! Every object is a yawed box or a sphere; one description feeds RGB, depth
//! and semantics, so the three always agree.

use crate::carla::SceneClass;
use crate::rng::Rng;
use crate::track::Track;

/// Surface appearance, read by the shader. Geometry never depends on it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Material {
    /// Facade with a window grid; `palette` picks the wall colour.
    Facade {
        palette: u8,
        lit_windows: bool,
    },
    Wall,
    Fence,
    Metal,
    SignFace,
    Bark,
    Foliage {
        tone: u8,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Box centred at `centre`, half extents along its own (forward, right, up)
    /// axes, rotated by `yaw` about z.
    Box {
        centre: [f64; 3],
        half: [f64; 3],
        yaw: f64,
    },
    Sphere {
        centre: [f64; 3],
        radius: f64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solid {
    pub shape: Shape,
    pub class: SceneClass,
    pub material: Material,
}

impl Solid {
    /// Centre on the ground plane and a radius that bounds the footprint.
    pub fn footprint(&self) -> ([f64; 2], f64) {
        match self.shape {
            Shape::Box { centre, half, .. } => (
                [centre[0], centre[1]],
                (half[0] * half[0] + half[1] * half[1]).sqrt(),
            ),
            Shape::Sphere { centre, radius } => ([centre[0], centre[1]], radius),
        }
    }

    /// The eight corners of the object's bounding box.
    pub fn corners(&self) -> [[f64; 3]; 8] {
        let (c, h, yaw) = match self.shape {
            Shape::Box { centre, half, yaw } => (centre, half, yaw),
            Shape::Sphere { centre, radius } => (centre, [radius; 3], 0.0),
        };
        let (sy, cy) = yaw.sin_cos();
        let mut out = [[0.0; 3]; 8];
        for (i, corner) in out.iter_mut().enumerate() {
            let a = if i & 1 == 0 { -h[0] } else { h[0] };
            let b = if i & 2 == 0 { -h[1] } else { h[1] };
            let z = if i & 4 == 0 { -h[2] } else { h[2] };
            *corner = [c[0] + a * cy - b * sy, c[1] + a * sy + b * cy, c[2] + z];
        }
        out
    }
}

/// A track and everything beside it.
#[derive(Debug, Clone)]
pub struct World {
    pub track: Track,
    pub solids: Vec<Solid>,
    /// Per-track-metre bucket index into `solids`, for culling: solids whose
    /// nearest track arc length falls in bucket `i` cover `[i*BUCKET, (i+1)*BUCKET)`.
    buckets: Vec<Vec<u32>>,
}

const BUCKET_M: f64 = 20.0;

impl World {
    /// Populates the sides of `track` from `rng`.
    pub fn generate(track: Track, rng: &mut Rng) -> World {
        let mut solids: Vec<(f64, Solid)> = Vec::new();
        for side in [-1.0f64, 1.0] {
            populate_side(&track, side, rng, &mut solids);
        }
        let n_buckets = (track.length() / BUCKET_M).ceil() as usize + 1;
        let mut buckets = vec![Vec::new(); n_buckets];
        let mut flat = Vec::with_capacity(solids.len());
        for (s, solid) in solids {
            let b = ((s / BUCKET_M) as usize).min(n_buckets - 1);
            buckets[b].push(flat.len() as u32);
            flat.push(solid);
        }
        World {
            track,
            solids: flat,
            buckets,
        }
    }

    /// Solids near the stretch of track `[s_from, s_to]` (plus one bucket of margin).
    pub fn solids_near(&self, s_from: f64, s_to: f64) -> impl Iterator<Item = &Solid> + '_ {
        let lo = ((s_from / BUCKET_M).floor().max(0.0) as usize).saturating_sub(1);
        let hi = ((s_to / BUCKET_M).ceil().max(0.0) as usize + 1).min(self.buckets.len() - 1);
        self.buckets[lo.min(hi)..=hi]
            .iter()
            .flatten()
            .map(|&i| &self.solids[i as usize])
    }
}

/// Keeps solids off the road and sidewalks, including those of other
/// stretches of the staircase road.
fn clear_of_road(track: &Track, solid: &Solid, margin: f64) -> bool {
    let keep_out = track.config.half_road() + track.config.sidewalk_width + margin;
    let (c, r) = solid.footprint();
    let mut probes = vec![c];
    if r > 0.5 {
        for corner in solid.corners().iter().take(4) {
            probes.push([corner[0], corner[1]]);
        }
    }
    probes.iter().all(|&p| {
        track
            .locate(p, None, 0.0)
            .is_none_or(|l| l.d.abs() > keep_out)
    })
}

fn populate_side(track: &Track, side: f64, rng: &mut Rng, out: &mut Vec<(f64, Solid)>) {
    let cfg = &track.config;
    let curb = cfg.half_road();
    let walk_out = curb + cfg.sidewalk_width;
    let length = track.length();

    // Street lamps and the occasional sign near the curb.
    let mut s = rng.range(3.0, 15.0);
    while s < length {
        let (p, yaw) = track.point_at(s, side * (curb + 0.5));
        let pole = Solid {
            shape: Shape::Box {
                centre: [p[0], p[1], cfg.curb_height + 3.0],
                half: [0.1, 0.1, 3.0],
                yaw,
            },
            class: SceneClass::Pole,
            material: Material::Metal,
        };
        out.push((s, pole));
        if rng.chance(0.3) {
            let sign = Solid {
                shape: Shape::Box {
                    centre: [p[0], p[1], cfg.curb_height + 2.4],
                    half: [0.05, 0.45, 0.45],
                    yaw,
                },
                class: SceneClass::TrafficSign,
                material: Material::SignFace,
            };
            out.push((s, sign));
        }
        s += rng.range(18.0, 30.0);
    }

    // Trees on the sidewalk's outer edge.
    let mut s = rng.range(5.0, 20.0);
    while s < length {
        if rng.chance(0.55) {
            let (p, yaw) = track.point_at(s, side * (walk_out - 0.8));
            let height = rng.range(2.2, 3.2);
            let trunk = Solid {
                shape: Shape::Box {
                    centre: [p[0], p[1], cfg.curb_height + height / 2.0],
                    half: [0.15, 0.15, height / 2.0],
                    yaw,
                },
                class: SceneClass::Vegetation,
                material: Material::Bark,
            };
            let radius = rng.range(1.2, 1.9);
            let crown = Solid {
                shape: Shape::Sphere {
                    centre: [p[0], p[1], cfg.curb_height + height + radius * 0.7],
                    radius,
                },
                class: SceneClass::Vegetation,
                material: Material::Foliage {
                    tone: rng.below(3) as u8,
                },
            };
            // The crown may overhang the sidewalk but not the road.
            if clear_of_road(track, &crown, 0.3 - cfg.sidewalk_width) {
                out.push((s, trunk));
                out.push((s, crown));
            }
        }
        s += rng.range(9.0, 16.0);
    }

    // Lots behind the sidewalk: buildings, or a wall / fence in front of grass and trees.
    let mut s = rng.range(0.0, 6.0);
    while s < length {
        let frontage = rng.range(7.0, 16.0);
        let roll = rng.uniform();
        let mid = s + frontage / 2.0;
        if roll < 0.68 {
            let setback = rng.range(0.3, 2.5);
            let depth = rng.range(8.0, 16.0);
            let height = rng.range(5.0, 22.0);
            let (p, yaw) = track.point_at(mid, side * (walk_out + setback + depth / 2.0));
            let building = Solid {
                shape: Shape::Box {
                    centre: [p[0], p[1], height / 2.0],
                    half: [frontage / 2.0 - 0.4, depth / 2.0, height / 2.0],
                    yaw,
                },
                class: SceneClass::Building,
                material: Material::Facade {
                    palette: rng.below(6) as u8,
                    lit_windows: rng.chance(0.4),
                },
            };
            if clear_of_road(track, &building, 0.2) {
                out.push((mid, building));
            }
        } else {
            let (class, material, height, thick) = if roll < 0.84 {
                (SceneClass::Wall, Material::Wall, rng.range(1.2, 2.5), 0.25)
            } else {
                (
                    SceneClass::Fence,
                    Material::Fence,
                    rng.range(1.0, 1.6),
                    0.08,
                )
            };
            let (p, yaw) = track.point_at(mid, side * (walk_out + 0.3));
            let barrier = Solid {
                shape: Shape::Box {
                    centre: [p[0], p[1], height / 2.0],
                    half: [frontage / 2.0 - 0.2, thick, height / 2.0],
                    yaw,
                },
                class,
                material,
            };
            if clear_of_road(track, &barrier, 0.05) {
                out.push((mid, barrier));
            }
            // Grass lot with a few trees behind it.
            for _ in 0..rng.below(3) {
                let ds = rng.range(-frontage / 2.0, frontage / 2.0);
                let (p, _) = track.point_at(mid + ds, side * (walk_out + rng.range(4.0, 12.0)));
                let radius = rng.range(1.8, 3.2);
                let crown = Solid {
                    shape: Shape::Sphere {
                        centre: [p[0], p[1], radius + rng.range(1.0, 2.5)],
                        radius,
                    },
                    class: SceneClass::Vegetation,
                    material: Material::Foliage {
                        tone: rng.below(3) as u8,
                    },
                };
                if clear_of_road(track, &crown, 0.5) {
                    out.push((mid + ds, crown));
                }
            }
        }
        s += frontage;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::TrackConfig;

    #[test]
    fn nothing_stands_on_the_road() {
        let mut rng = Rng::new(9);
        let track = Track::generate(&TrackConfig::default(), 1500.0, &mut rng);
        let world = World::generate(track, &mut rng);
        assert!(world.solids.len() > 100);
        let curb = world.track.config.half_road();
        for solid in &world.solids {
            for c in solid.corners().iter().take(4) {
                if let Some(l) = world.track.locate([c[0], c[1]], None, 0.0) {
                    assert!(l.d.abs() > curb, "{solid:?} reaches onto the road at {l:?}");
                }
            }
        }
    }
}
