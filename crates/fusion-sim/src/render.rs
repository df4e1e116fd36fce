//! Software renderer: one ray per pixel gives RGB, depth and semantics.
//!
//! The ground (road, markings, curbs, sidewalks, grass) is intersected
//! analytically against the road's centreline description; solids are
//! ray-cast only inside their projected screen rectangle, z-buffer style.
//! Depth is the hit's camera-forward distance, as CARLA's depth camera
//! reports it: rays are scaled so their forward component is 1, so the ray
//! parameter at a hit is the depth. Weather enters only in [`shade`], after
//! all geometry is fixed, so it can never change depth or semantics.

use crate::camera::CameraSpec;
use crate::carla::SceneClass;
use crate::frame::{Frame, MAX_DEPTH_M};
use crate::rng::Rng;
use crate::town::{junction_offset, RoadPiece};
use crate::track::Segment;
use crate::weather::{Atmosphere, Rgb};
use crate::world::{Material, Shape, World};

/// Where the car is: centre on the ground, heading (radians, CARLA
/// convention) and its arc length along the track (a search hint).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewPose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub track_s: f64,
}

/// How far ahead and behind (in track arc length) geometry is gathered.
const LOOK_BEHIND_M: f64 = 40.0;
const LOOK_AHEAD_M: f64 = 160.0;
/// Solids farther than this from the camera are not drawn (haze hides them).
const DRAW_DISTANCE_M: f32 = 140.0;
const NEAR_M: f32 = 0.05;

/// Lane marking widths and dash pattern, metres.
const MARK_HALF_WIDTH: f32 = 0.1;
const EDGE_LINE_INSET: f32 = 0.3;
const DASH_ON: f32 = 3.0;
const DASH_PERIOD: f32 = 9.0;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Surface {
    Sky,
    Asphalt,
    Marking,
    Sidewalk,
    Curb,
    Grass,
    Solid(Material),
}

#[derive(Debug, Clone, Copy)]
struct Hit {
    t: f32,
    class: SceneClass,
    surface: Surface,
    normal: [f32; 3],
    /// Surface coordinates for patterns (facade: along, up), metres.
    uv: [f32; 2],
}

const SKY_HIT: Hit = Hit {
    t: MAX_DEPTH_M,
    class: SceneClass::Sky,
    surface: Surface::Sky,
    normal: [0.0, 0.0, 1.0],
    uv: [0.0, 0.0],
};

/// A road segment relative to the camera, prepared for per-pixel queries.
#[derive(Debug, Clone, Copy)]
enum LocalSegment {
    Straight {
        origin: [f32; 2],
        tangent: [f32; 2],
        length: f32,
        s0: f32,
    },
    Arc {
        centre: [f32; 2],
        radius: f32,
        sign: f32,
        a0: [f32; 2],
        a1: [f32; 2],
        s0: f32,
    },
    /// A town junction square (no markings): its ground offset comes from
    /// [`crate::town::junction_offset`].
    Junction {
        centre: [f32; 2],
        arms: [bool; 4],
        half_size: f32,
        corner_radius: f32,
        half_road: f32,
    },
}

impl LocalSegment {
    /// (signed lateral offset, segment) if `p` lies in the segment's slice.
    #[inline]
    fn lateral(&self, p: [f32; 2]) -> Option<f32> {
        match *self {
            LocalSegment::Straight {
                origin,
                tangent,
                length,
                ..
            } => {
                let (dx, dy) = (p[0] - origin[0], p[1] - origin[1]);
                let u = dx * tangent[0] + dy * tangent[1];
                (0.0..=length)
                    .contains(&u)
                    .then(|| -dx * tangent[1] + dy * tangent[0])
            }
            LocalSegment::Arc {
                centre,
                radius,
                sign,
                a0,
                a1,
                ..
            } => {
                let (vx, vy) = (p[0] - centre[0], p[1] - centre[1]);
                // Inside the wedge swept from a0 to a1 (at most 180 degrees).
                let c0 = (a0[0] * vy - a0[1] * vx) * sign;
                let c1 = (vx * a1[1] - vy * a1[0]) * sign;
                (c0 >= 0.0 && c1 >= 0.0).then(|| sign * (radius - (vx * vx + vy * vy).sqrt()))
            }
            LocalSegment::Junction {
                centre,
                arms,
                half_size,
                corner_radius,
                half_road,
            } => junction_offset(
                [p[0] - centre[0], p[1] - centre[1]],
                arms,
                half_size,
                corner_radius,
                half_road,
            ),
        }
    }

    /// Whether lane markings are painted on it (not inside junctions).
    #[inline]
    fn marked(&self) -> bool {
        !matches!(self, LocalSegment::Junction { .. })
    }

    /// Track arc length of `p` (only called for points known to be inside).
    fn arc_length(&self, p: [f32; 2]) -> f32 {
        match *self {
            LocalSegment::Straight {
                origin,
                tangent,
                s0,
                ..
            } => s0 + (p[0] - origin[0]) * tangent[0] + (p[1] - origin[1]) * tangent[1],
            LocalSegment::Arc {
                centre,
                radius,
                sign,
                a0,
                s0,
                ..
            } => {
                let (vx, vy) = (p[0] - centre[0], p[1] - centre[1]);
                let angle = (a0[0] * vy - a0[1] * vx).atan2(a0[0] * vx + a0[1] * vy);
                s0 + angle * sign * radius
            }
            LocalSegment::Junction { .. } => 0.0,
        }
    }
}

/// A solid relative to the camera.
#[derive(Debug, Clone, Copy)]
struct LocalSolid {
    shape: LocalShape,
    class: SceneClass,
    material: Material,
    /// Screen rectangle (inclusive), in pixels.
    cols: (u32, u32),
    rows: (u32, u32),
    /// Below every ray parameter at which it can be hit, by a margin
    /// well above the rounding of [`LocalSolid::intersect`]: a ray whose
    /// nearest hit so far is at most this misses it (a ray's parameter is
    /// the camera-forward distance, at least its bounding box's nearest corner's).
    t_floor: f32,
}

#[derive(Debug, Clone, Copy)]
enum LocalShape {
    Box {
        centre: [f32; 3],
        half: [f32; 3],
        cos: f32,
        sin: f32,
    },
    Sphere {
        centre: [f32; 3],
        radius: f32,
    },
}

/// Reusable renderer for one camera; keeps its buffers between frames.
#[derive(Debug, Clone)]
pub struct Renderer {
    camera: CameraSpec,
    /// Camera-frame rays (forward = 1, right, down) per pixel.
    rays: Vec<[f32; 2]>,
    /// This frame's world-frame rays per pixel ([`Basis::ray`]), computed once
    /// for the ground, the solids and the shading.
    dirs: Vec<[f32; 3]>,
    hits: Vec<Hit>,
    segments: Vec<LocalSegment>,
    /// Per segment, a disk around its centreline ([`SegmentBound`]).
    bounds: Vec<SegmentBound>,
    /// Per run of pixels, the segments that can hold its ground points.
    near: NearSegments,
    /// Shade the RGB image ([`Renderer::set_colour`]).
    colour: bool,
    solids: Vec<LocalSolid>,
}

impl Renderer {
    pub fn new(camera: CameraSpec) -> Renderer {
        let mut rays = Vec::with_capacity((camera.width * camera.height) as usize);
        for row in 0..camera.height {
            for col in 0..camera.width {
                let [_, u, v] = camera.ray_camera(col, row);
                rays.push([u, v]);
            }
        }
        Renderer {
            camera,
            rays,
            dirs: Vec::new(),
            hits: Vec::new(),
            segments: Vec::new(),
            bounds: Vec::new(),
            near: NearSegments::default(),
            solids: Vec::new(),
            colour: true,
        }
    }

    pub fn camera(&self) -> &CameraSpec {
        &self.camera
    }

    /// Whether [`Renderer::render`] shades the RGB image (the default). Off,
    /// a frame keeps its depth and classes, which come from the same ray
    /// hits, and its RGB is black: for a driver that never looks at the
    /// colour image (a drive with the RGB camera failed), whose shading is
    /// a third of the renderer's time.
    pub fn set_colour(&mut self, colour: bool) {
        self.colour = colour;
    }

    /// Renders the view from `pose` into `out` (resized if needed).
    /// `noise_seed` varies per-frame effects such as rain streaks.
    pub fn render(
        &mut self,
        world: &World,
        pose: ViewPose,
        atmosphere: &Atmosphere,
        noise_seed: u64,
        out: &mut Frame,
    ) {
        self.render_searching(world, pose, atmosphere, noise_seed, out, Search::Pruned);
    }

    /// [`Renderer::render`], pruning the per-pixel searches or not (the
    /// tests check that pruning changes no pixel).
    pub(crate) fn render_searching(
        &mut self,
        world: &World,
        pose: ViewPose,
        atmosphere: &Atmosphere,
        noise_seed: u64,
        out: &mut Frame,
        search: Search,
    ) {
        let pruned = search == Search::Pruned;
        let cam = self.camera;
        let w = cam.width;
        if out.width != w || out.height != cam.height {
            *out = Frame::new(w, cam.height);
        }
        let m = cam.mount;
        let (sy, cy) = pose.yaw.sin_cos();
        // Camera position in the world; geometry below is relative to it.
        let cam_x = pose.x + m.x as f64 * cy - m.y as f64 * sy;
        let cam_y = pose.y + m.x as f64 * sy + m.y as f64 * cy;
        let oz = m.z;
        let yaw = (pose.yaw + (m.yaw_deg as f64).to_radians()) as f32;
        let pitch = m.pitch_deg.to_radians();
        let (sp, cp) = pitch.sin_cos();
        let (syw, cyw) = yaw.sin_cos();
        let basis = Basis {
            forward: [cp * cyw, cp * syw, sp],
            right: [-syw, cyw, 0.0],
            down: [sp * cyw, sp * syw, -cp],
        };

        self.prepare_segments(world, pose.track_s, cam_x, cam_y, yaw as f64);
        self.prepare_solids(world, pose.track_s, cam_x, cam_y, oz, &basis);

        let tc = world.track.config.clone();
        let ground = Ground {
            curb: tc.half_road() as f32,
            walk_out: (tc.half_road() + tc.sidewalk_width) as f32,
            curb_h: tc.curb_height as f32,
            oz,
        };
        self.dirs.clear();
        self.dirs
            .extend(self.rays.iter().map(|&[u, v]| basis.ray(u, v)));
        debug_assert_eq!(self.bounds.len(), self.segments.len());
        self.near.gather(&self.bounds, &self.dirs, w, &ground);
        self.hits.clear();
        for (row, row_dirs) in self.dirs.chunks_exact(w as usize).enumerate() {
            let row_z = self.near.row_z[row];
            for (k, run) in row_dirs.chunks(RUN_PX as usize).enumerate() {
                let near = self.near.of(row * self.near.runs_per_row as usize + k);
                for &d in run {
                    // The lists hold for the ray height they were gathered for
                    // (every ray of a row has it: the renderer has no roll).
                    let near = if pruned && d[2] == row_z {
                        near
                    } else {
                        self.near.everything()
                    };
                    self.hits.push(ground.intersect(&self.segments, near, d));
                }
            }
        }
        for solid in &self.solids {
            for row in solid.rows.0..=solid.rows.1 {
                for col in solid.cols.0..=solid.cols.1 {
                    let i = (row * w + col) as usize;
                    if pruned && self.hits[i].t <= solid.t_floor {
                        continue;
                    }
                    let d = self.dirs[i];
                    if let Some(hit) = solid.intersect([0.0, 0.0, oz], d, self.hits[i].t) {
                        self.hits[i] = hit;
                    }
                }
            }
        }

        let offset = [cam_x as f32, cam_y as f32];
        let sun = atmosphere.sun_direction();
        for (i, hit) in self.hits.iter().enumerate() {
            if self.colour {
                let d = self.dirs[i];
                let rgb = shade(hit, d, [offset[0], offset[1], oz], atmosphere, sun);
                out.rgb[i * 3..i * 3 + 3].copy_from_slice(&rgb.map(to_u8));
            }
            out.depth_m[i] = hit.t.min(MAX_DEPTH_M);
            out.class[i] = hit.class;
        }
        if !self.colour {
            out.rgb.fill(0);
        } else if atmosphere.rain > 0.0 {
            draw_rain(out, atmosphere, noise_seed);
        }
    }

    fn prepare_segments(&mut self, world: &World, s: f64, cam_x: f64, cam_y: f64, yaw: f64) {
        self.segments.clear();
        self.bounds.clear();
        let rel = |p: [f64; 2]| [(p[0] - cam_x) as f32, (p[1] - cam_y) as f32];
        let rel64 = |p: [f64; 2]| [p[0] - cam_x, p[1] - cam_y];
        let track = &world.track;
        let segments: Vec<&Segment> = match &world.town {
            None => {
                let lo = track.segment_index_at(s - LOOK_BEHIND_M);
                let hi = track.segment_index_at(s + LOOK_AHEAD_M);
                track.segments[lo..=hi].iter().collect()
            }
            Some(town) => {
                let tc = &town.track_config;
                let margin = tc.half_road() + tc.sidewalk_width;
                let mut streets = Vec::new();
                for piece in &town.pieces {
                    let (c, r) = piece.bounds();
                    if !in_view([c[0] - cam_x, c[1] - cam_y], r + margin, yaw, LOOK_AHEAD_M) {
                        continue;
                    }
                    match piece {
                        RoadPiece::Street(seg) => streets.push(seg),
                        RoadPiece::Junction(j) => {
                            self.segments.push(LocalSegment::Junction {
                                centre: rel(j.centre),
                                arms: j.arms,
                                half_size: j.half_size as f32,
                                corner_radius: j.corner_radius as f32,
                                half_road: tc.half_road() as f32,
                            });
                            // No offset at all outside its square.
                            self.bounds.push(SegmentBound {
                                centre: rel64(j.centre),
                                radius: j.half_size * std::f64::consts::SQRT_2,
                            });
                        }
                    }
                }
                streets
            }
        };
        for seg in segments {
            let local = match seg.arc_centre() {
                None => {
                    let (sn, cs) = seg.start_yaw.sin_cos();
                    LocalSegment::Straight {
                        origin: rel(seg.start),
                        tangent: [cs as f32, sn as f32],
                        length: seg.length as f32,
                        s0: seg.s0 as f32,
                    }
                }
                Some(c) => {
                    let (end, _) = seg.pose_at(seg.length);
                    let radius = 1.0 / seg.curvature.abs();
                    let unit = |p: [f64; 2]| {
                        [
                            ((p[0] - c[0]) / radius) as f32,
                            ((p[1] - c[1]) / radius) as f32,
                        ]
                    };
                    LocalSegment::Arc {
                        centre: rel(c),
                        radius: radius as f32,
                        sign: seg.curvature.signum() as f32,
                        a0: unit(seg.start),
                        a1: unit(end),
                        s0: seg.s0 as f32,
                    }
                }
            };
            self.segments.push(local);
            // Every centreline point is within half the arc length of the middle one.
            self.bounds.push(SegmentBound {
                centre: rel64(seg.pose_at(seg.length / 2.0).0),
                radius: seg.length / 2.0,
            });
        }
    }

    fn prepare_solids(
        &mut self,
        world: &World,
        s: f64,
        cam_x: f64,
        cam_y: f64,
        oz: f32,
        basis: &Basis,
    ) {
        self.solids.clear();
        let cam = self.camera;
        let f = cam.focal_px();
        let (w, h) = (cam.width as f32, cam.height as f32);
        let yaw = basis.forward[1].atan2(basis.forward[0]) as f64;
        let in_town = world.town.is_some();
        let candidates = world.solids_in_view(
            s,
            LOOK_BEHIND_M,
            LOOK_AHEAD_M,
            [cam_x, cam_y],
            DRAW_DISTANCE_M as f64,
        );
        for solid in candidates {
            let ([fx, fy], radius) = solid.footprint();
            let (dx, dy) = ((fx - cam_x) as f32, (fy - cam_y) as f32);
            if (dx * dx + dy * dy).sqrt() - radius as f32 > DRAW_DISTANCE_M {
                continue;
            }
            // A town has solids all around; skip those outside the view
            // wedge before projecting their corners.
            if in_town
                && !in_view(
                    [dx as f64, dy as f64],
                    radius + 0.5,
                    yaw,
                    DRAW_DISTANCE_M as f64,
                )
            {
                continue;
            }
            // Screen rectangle of the part of the bounding box in front of
            // the near plane: its corners there, plus where its edges cross it.
            let corners = solid.corners().map(|c| {
                [
                    (c[0] - cam_x) as f32,
                    (c[1] - cam_y) as f32,
                    c[2] as f32 - oz,
                ]
            });
            let z = corners.map(|p| dot(p, basis.forward));
            if z.iter().all(|&z| z <= NEAR_M) {
                continue;
            }
            let (mut c0, mut c1, mut r0, mut r1) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
            let mut include = |p: [f32; 3], z: f32| {
                let col = f * dot(p, basis.right) / z + w / 2.0;
                let row = f * dot(p, basis.down) / z + h / 2.0;
                c0 = c0.min(col);
                c1 = c1.max(col);
                r0 = r0.min(row);
                r1 = r1.max(row);
            };
            for i in 0..8 {
                if z[i] > NEAR_M {
                    include(corners[i], z[i]);
                }
                for bit in [1, 2, 4] {
                    let j = i ^ bit;
                    if j > i && (z[i] > NEAR_M) != (z[j] > NEAR_M) {
                        let k = (NEAR_M - z[i]) / (z[j] - z[i]);
                        let p =
                            [0, 1, 2].map(|a| corners[i][a] + k * (corners[j][a] - corners[i][a]));
                        include(p, NEAR_M);
                    }
                }
            }
            if c1 < 0.0 || r1 < 0.0 || c0 > w - 1.0 || r0 > h - 1.0 {
                continue;
            }
            let clamp = |x: f32, hi: f32| x.floor().clamp(0.0, hi) as u32;
            let shape = match solid.shape {
                Shape::Box { centre, half, yaw } => {
                    let (sn, cs) = yaw.sin_cos();
                    LocalShape::Box {
                        centre: [
                            (centre[0] - cam_x) as f32,
                            (centre[1] - cam_y) as f32,
                            centre[2] as f32,
                        ],
                        half: half.map(|x| x as f32),
                        cos: cs as f32,
                        sin: sn as f32,
                    }
                }
                Shape::Sphere { centre, radius } => LocalShape::Sphere {
                    centre: [
                        (centre[0] - cam_x) as f32,
                        (centre[1] - cam_y) as f32,
                        centre[2] as f32,
                    ],
                    radius: radius as f32,
                },
            };
            let z_min = z.iter().copied().fold(f32::MAX, f32::min);
            self.solids.push(LocalSolid {
                shape,
                class: solid.class,
                material: solid.material,
                t_floor: z_min - (1e-3 * z_min.abs() + 0.01),
                cols: (clamp(c0, w - 1.0), clamp(c1 + 1.0, w - 1.0)),
                rows: (clamp(r0, h - 1.0), clamp(r1 + 1.0, h - 1.0)),
            });
        }
    }
}

/// Half-angle of the horizontal wedge the camera can see, with margin: a
/// 90-degree FOV pitched down sees about 55 degrees to the side at the
/// bottom corners.
const VIEW_HALF_ANGLE_DEG: f64 = 62.0;

/// Whether a circle (centre `c` relative to the camera, radius `r`) meets
/// the camera's horizontal view wedge of heading `yaw` out to `range`.
fn in_view(c: [f64; 2], r: f64, yaw: f64, range: f64) -> bool {
    let dist = (c[0] * c[0] + c[1] * c[1]).sqrt();
    if dist - r > range {
        return false;
    }
    if dist <= r {
        return true;
    }
    let (sy, cy) = yaw.sin_cos();
    let f = c[0] * cy + c[1] * sy;
    let side = (-c[0] * sy + c[1] * cy).abs();
    let (sa, ca) = VIEW_HALF_ANGLE_DEG.to_radians().sin_cos();
    if f > 0.0 && side * ca <= f * sa {
        return true;
    }
    // Distance from the centre to the wedge's edge ray (ca, sa).
    let along = f * ca + side * sa;
    let perp = if along > 0.0 {
        (f * sa - side * ca).abs()
    } else {
        dist
    };
    perp <= r
}

struct Basis {
    forward: [f32; 3],
    right: [f32; 3],
    down: [f32; 3],
}

impl Basis {
    /// World direction of camera ray (1, u, v).
    #[inline]
    fn ray(&self, u: f32, v: f32) -> [f32; 3] {
        [
            self.forward[0] + u * self.right[0] + v * self.down[0],
            self.forward[1] + u * self.right[1] + v * self.down[1],
            self.forward[2] + u * self.right[2] + v * self.down[2],
        ]
    }
}

#[inline]
fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// How [`Renderer::render_searching`] searches per pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Search {
    /// Only the segments near the pixel's run, and only the solids its
    /// nearest hit so far leaves room for.
    Pruned,
    /// Every segment and every solid whose rectangle covers the pixel.
    #[cfg_attr(not(test), allow(dead_code))]
    Exhaustive,
}

/// A disk around a segment's centreline, relative to the camera: a point
/// farther than `radius + x` from `centre` has no lateral offset of at most
/// `x` on the segment (a larger one, or none).
#[derive(Debug, Clone, Copy)]
struct SegmentBound {
    centre: [f64; 2],
    radius: f64,
}

/// Pixels of a row that share one list of nearby segments.
const RUN_PX: u32 = 16;

/// Per run of [`RUN_PX`] pixels of a row, the segments on which its ground
/// points (at curb height and on the road) can have a lateral offset of at
/// most the sidewalk's outer edge. [`Ground::lateral`] over such a list
/// gives what it gives over every segment whenever the answer matters:
/// every segment left out has a larger offset there, or none.
#[derive(Debug, Clone, Default)]
struct NearSegments {
    /// Every segment, in order (for rays the lists were not gathered for).
    all: Vec<u32>,
    /// The z of the rays of each row the lists were gathered for.
    row_z: Vec<f32>,
    runs_per_row: u32,
    /// Segment indices, ascending per run, and where each run's list starts.
    top: Vec<u32>,
    top_start: Vec<u32>,
    road: Vec<u32>,
    road_start: Vec<u32>,
}

/// The segment lists [`Ground::intersect`] searches for one ray.
#[derive(Debug, Clone, Copy)]
struct Near<'a> {
    top: &'a [u32],
    road: &'a [u32],
    /// Every segment: the road point's fallback when its list has no
    /// offset within the bound (the curb-face case then needs the exact best).
    all: &'a [u32],
}

impl NearSegments {
    fn gather(&mut self, bounds: &[SegmentBound], dirs: &[[f32; 3]], w: u32, ground: &Ground) {
        self.all.clear();
        self.all.extend(0..bounds.len() as u32);
        self.row_z.clear();
        self.runs_per_row = w.div_ceil(RUN_PX);
        for list in [&mut self.top, &mut self.road] {
            list.clear();
        }
        self.top_start.clear();
        self.road_start.clear();
        self.top_start.push(0);
        self.road_start.push(0);
        let lateral = ground.walk_out as f64;
        for row in dirs.chunks_exact(w as usize) {
            let z = row[0][2];
            self.row_z.push(z);
            for run in row.chunks(RUN_PX as usize) {
                // Rays at or above the horizon hit no ground (Ground::intersect).
                if z < -1e-6 {
                    let ends = [run[0], run[run.len() - 1]];
                    for (list, height) in [(&mut self.top, ground.curb_h), (&mut self.road, 0.0)] {
                        let t = ((height - ground.oz) / z) as f64;
                        let [a, b] = ends.map(|d| [t * d[0] as f64, t * d[1] as f64]);
                        near_run(bounds, a, b, lateral, list);
                    }
                }
                self.top_start.push(self.top.len() as u32);
                self.road_start.push(self.road.len() as u32);
            }
        }
    }

    /// The lists of run `k` (row-major).
    fn of(&self, k: usize) -> Near<'_> {
        Near {
            top: &self.top[self.top_start[k] as usize..self.top_start[k + 1] as usize],
            road: &self.road[self.road_start[k] as usize..self.road_start[k + 1] as usize],
            all: &self.all,
        }
    }

    fn everything(&self) -> Near<'_> {
        Near {
            top: &self.all,
            road: &self.all,
            all: &self.all,
        }
    }
}

/// Appends, in order, the segments whose bound, widened by `lateral`, meets
/// the ground points of a run: they lie on the line from `a` to `b` (the
/// run's end rays at one height), up to rounding, which the margin covers
/// with room to spare.
fn near_run(bounds: &[SegmentBound], a: [f64; 2], b: [f64; 2], lateral: f64, out: &mut Vec<u32>) {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    let scale = a[0].abs() + a[1].abs() + b[0].abs() + b[1].abs();
    for (i, bound) in bounds.iter().enumerate() {
        let c = bound.centre;
        let ac = [c[0] - a[0], c[1] - a[1]];
        let k = if len2 > 0.0 {
            ((ac[0] * ab[0] + ac[1] * ab[1]) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let (dx, dy) = (ac[0] - k * ab[0], ac[1] - k * ab[1]);
        let margin = 0.25 + 1e-4 * (scale + c[0].abs() + c[1].abs() + bound.radius);
        let reach = bound.radius + lateral + margin;
        if dx * dx + dy * dy <= reach * reach {
            out.push(i as u32);
        }
    }
}

struct Ground {
    curb: f32,
    walk_out: f32,
    curb_h: f32,
    oz: f32,
}

impl Ground {
    /// The smallest |lateral offset| of `p` over the segments `near` names,
    /// the first of equals winning.
    #[inline]
    fn lateral(segments: &[LocalSegment], near: &[u32], p: [f32; 2]) -> Option<(f32, usize)> {
        let mut best: Option<(f32, usize)> = None;
        for &i in near {
            if let Some(d) = segments[i as usize].lateral(p) {
                if best.is_none_or(|(b, _)| d.abs() < b.abs()) {
                    best = Some((d, i as usize));
                }
            }
        }
        best
    }

    /// Road, curb face, sidewalk or grass: the sidewalk and everything
    /// beyond it are a plane `curb_h` above the road.
    fn intersect(&self, segments: &[LocalSegment], near: Near, d: [f32; 3]) -> Hit {
        if d[2] >= -1e-6 {
            return SKY_HIT;
        }
        let t_top = (self.curb_h - self.oz) / d[2];
        let p_top = [t_top * d[0], t_top * d[1]];
        // Beyond `walk_out` everything is grass, so the near list suffices.
        let top = Self::lateral(segments, near.top, p_top);
        let up = [0.0, 0.0, 1.0];
        match top {
            Some((lat, _)) if lat.abs() <= self.curb => {
                // Over the carriageway at curb height: it lands on the road
                // unless it meets a curb face on the way down.
                let t_road = -self.oz / d[2];
                let p_road = [t_road * d[0], t_road * d[1]];
                let road = match Self::lateral(segments, near.road, p_road) {
                    Some((lat, seg)) if lat.abs() <= self.walk_out => Some((lat, seg)),
                    _ => Self::lateral(segments, near.all, p_road),
                };
                match road {
                    Some((lat_road, seg)) if lat_road.abs() <= self.curb => {
                        let a = lat_road.abs();
                        let marked = segments[seg].marked();
                        let on_edge_line =
                            marked && (a - (self.curb - EDGE_LINE_INSET)).abs() < MARK_HALF_WIDTH;
                        let on_dash = marked
                            && a < MARK_HALF_WIDTH
                            && segments[seg].arc_length(p_road).rem_euclid(DASH_PERIOD) < DASH_ON;
                        let marking = on_edge_line || on_dash;
                        Hit {
                            t: t_road.min(MAX_DEPTH_M),
                            class: if marking {
                                SceneClass::RoadLine
                            } else {
                                SceneClass::Road
                            },
                            surface: if marking {
                                Surface::Marking
                            } else {
                                Surface::Asphalt
                            },
                            normal: up,
                            uv: [0.0, 0.0],
                        }
                    }
                    other => {
                        // Where the ray crosses |lateral| == curb between the two heights.
                        let t = match other {
                            Some((lat_road, _)) => {
                                let k = (self.curb - lat.abs())
                                    / (lat_road.abs() - lat.abs()).max(1e-6);
                                t_top + (t_road - t_top) * k.clamp(0.0, 1.0)
                            }
                            None => t_road,
                        };
                        // A curb face seen from the road faces back along the ray.
                        let hl = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-6);
                        Hit {
                            t: t.min(MAX_DEPTH_M),
                            class: SceneClass::Sidewalk,
                            surface: Surface::Curb,
                            normal: [-d[0] / hl, -d[1] / hl, 0.0],
                            uv: [0.0, 0.0],
                        }
                    }
                }
            }
            Some((lat, _)) if lat.abs() <= self.walk_out => Hit {
                t: t_top.min(MAX_DEPTH_M),
                class: SceneClass::Sidewalk,
                surface: Surface::Sidewalk,
                normal: up,
                uv: [lat.abs() - self.curb, 0.0],
            },
            _ => Hit {
                t: t_top.min(MAX_DEPTH_M),
                class: SceneClass::Terrain,
                surface: Surface::Grass,
                normal: up,
                uv: [0.0, 0.0],
            },
        }
    }
}

impl LocalSolid {
    /// Nearest hit closer than `t_max`.
    fn intersect(&self, o: [f32; 3], d: [f32; 3], t_max: f32) -> Option<Hit> {
        match self.shape {
            LocalShape::Box {
                centre,
                half,
                cos,
                sin,
            } => {
                // Into the box frame: rotate by -yaw about z.
                let rel = [o[0] - centre[0], o[1] - centre[1], o[2] - centre[2]];
                let lo = [
                    rel[0] * cos + rel[1] * sin,
                    -rel[0] * sin + rel[1] * cos,
                    rel[2],
                ];
                let ld = [d[0] * cos + d[1] * sin, -d[0] * sin + d[1] * cos, d[2]];
                let mut t_near = f32::MIN;
                let mut t_far = f32::MAX;
                let mut axis = 0;
                for k in 0..3 {
                    if ld[k].abs() < 1e-9 {
                        if lo[k].abs() > half[k] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / ld[k];
                    let mut t0 = (-half[k] - lo[k]) * inv;
                    let mut t1 = (half[k] - lo[k]) * inv;
                    if t0 > t1 {
                        std::mem::swap(&mut t0, &mut t1);
                    }
                    if t0 > t_near {
                        t_near = t0;
                        axis = k;
                    }
                    t_far = t_far.min(t1);
                }
                if t_near > t_far || t_near < NEAR_M || t_near >= t_max {
                    return None;
                }
                let p = [
                    lo[0] + t_near * ld[0],
                    lo[1] + t_near * ld[1],
                    lo[2] + t_near * ld[2],
                ];
                let s = -ld[axis].signum();
                let local_n = match axis {
                    0 => [s, 0.0, 0.0],
                    1 => [0.0, s, 0.0],
                    _ => [0.0, 0.0, s],
                };
                let normal = [
                    local_n[0] * cos - local_n[1] * sin,
                    local_n[0] * sin + local_n[1] * cos,
                    local_n[2],
                ];
                // Facade coordinates: along the face, and height above the base.
                let along = if axis == 0 {
                    p[1] + half[1]
                } else {
                    p[0] + half[0]
                };
                let uv = [along, p[2] + half[2]];
                Some(Hit {
                    t: t_near,
                    class: self.class,
                    surface: Surface::Solid(self.material),
                    normal,
                    uv,
                })
            }
            LocalShape::Sphere { centre, radius } => {
                let oc = [o[0] - centre[0], o[1] - centre[1], o[2] - centre[2]];
                let a = dot(d, d);
                let b = dot(oc, d);
                let c = dot(oc, oc) - radius * radius;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t < NEAR_M || t >= t_max {
                    return None;
                }
                let p = [oc[0] + t * d[0], oc[1] + t * d[1], oc[2] + t * d[2]];
                let normal = p.map(|x| x / radius);
                Some(Hit {
                    t,
                    class: self.class,
                    surface: Surface::Solid(self.material),
                    normal,
                    uv: [p[0] + centre[0], p[1] + centre[1] + p[2]],
                })
            }
        }
    }
}

// ---------------------------------------------------------------- shading

fn to_u8(x: f32) -> u8 {
    (x.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

fn hash2(x: i32, y: i32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8DA6_B343) ^ (y as u32).wrapping_mul(0xD816_3841);
    h = (h ^ (h >> 13)).wrapping_mul(0x5BD1_E995);
    h ^= h >> 15;
    // Times 2^-24 is exact, and the same as the division by 2^24.
    (h & 0x00FF_FFFF) as f32 * (1.0 / 16_777_216.0)
}

/// Smooth value noise in [0, 1).
/// `floor` without a libm call (baseline x86-64 has no rounding instruction).
#[inline]
fn floor_i32(x: f32) -> i32 {
    let i = x as i32;
    i - (x < i as f32) as i32
}

fn value_noise(x: f32, y: f32) -> f32 {
    let (xi, yi) = (floor_i32(x), floor_i32(y));
    let (xf, yf) = (xi as f32, yi as f32);
    let (tx, ty) = (x - xf, y - yf);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let a = hash2(xi, yi);
    let b = hash2(xi + 1, yi);
    let c = hash2(xi, yi + 1);
    let d = hash2(xi + 1, yi + 1);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

fn mul(a: Rgb, k: f32) -> Rgb {
    [a[0] * k, a[1] * k, a[2] * k]
}

fn add(a: Rgb, b: Rgb) -> Rgb {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn modulate(a: Rgb, b: Rgb) -> Rgb {
    [a[0] * b[0], a[1] * b[1], a[2] * b[2]]
}

fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

fn normalize(v: [f32; 3]) -> [f32; 3] {
    let n = dot(v, v).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

const FACADES: [Rgb; 6] = [
    [0.74, 0.64, 0.5],
    [0.58, 0.32, 0.26],
    [0.82, 0.8, 0.74],
    [0.47, 0.49, 0.52],
    [0.64, 0.57, 0.43],
    [0.52, 0.4, 0.32],
];
const PAINTS: [Rgb; 8] = [
    [0.75, 0.08, 0.07],
    [0.1, 0.2, 0.55],
    [0.85, 0.85, 0.83],
    [0.08, 0.08, 0.09],
    [0.5, 0.52, 0.55],
    [0.85, 0.7, 0.1],
    [0.15, 0.4, 0.2],
    [0.45, 0.25, 0.12],
];
const CLOTHES: [Rgb; 6] = [
    [0.15, 0.18, 0.35],
    [0.45, 0.1, 0.1],
    [0.2, 0.2, 0.2],
    [0.6, 0.55, 0.45],
    [0.1, 0.35, 0.3],
    [0.55, 0.45, 0.6],
];
const LAMPS: [Rgb; 3] = [[1.0, 0.12, 0.08], [1.0, 0.65, 0.05], [0.15, 1.0, 0.35]];
const FOLIAGE: [Rgb; 3] = [[0.2, 0.38, 0.13], [0.27, 0.44, 0.16], [0.16, 0.31, 0.15]];

/// Colour of the sky (and of what is reflected in wet surfaces) along unit direction `dn`.
fn sky(dn: [f32; 3], a: &Atmosphere, sun: [f32; 3]) -> Rgb {
    sky_with(dn, a, sun, true)
}

/// The sky, optionally without clouds (reflections are too blurred to show them).
fn sky_with(dn: [f32; 3], a: &Atmosphere, sun: [f32; 3], clouds: bool) -> Rgb {
    let up = dn[2].max(0.0);
    let mut c = mix(a.sky_horizon, a.sky_zenith, (up * 2.5).min(1.0).sqrt());
    let cos_sun = dot(dn, sun).max(0.0);
    let glow = cos_sun.powi(8) * 0.45 + cos_sun.powi(256) * 2.0;
    c = add(c, mul(a.sun_colour, glow * (1.0 - 0.6 * a.cloudiness)));
    if clouds && a.cloudiness > 0.0 && up > 0.01 {
        let (px, py) = (dn[0] / (up + 0.15) * 3.0, dn[1] / (up + 0.15) * 3.0);
        let n = value_noise(px, py) * 0.65 + value_noise(px * 2.7, py * 2.7) * 0.35;
        let cover = ((n - (1.0 - a.cloudiness)) * 3.0).clamp(0.0, 1.0);
        c = mix(c, mul(a.sky_horizon, 0.9), cover * 0.8);
    }
    c
}

fn shade(hit: &Hit, d: [f32; 3], origin: [f32; 3], a: &Atmosphere, sun: [f32; 3]) -> Rgb {
    let dn = normalize(d);
    if hit.surface == Surface::Sky {
        return mul(sky(dn, a, sun), a.exposure);
    }
    let p = [
        origin[0] + hit.t * d[0],
        origin[1] + hit.t * d[1],
        origin[2] + hit.t * d[2],
    ];
    // Evaluated only by the surfaces that use them.
    let grain = || value_noise(p[0] * 3.1, p[1] * 3.1);
    let blotch = || value_noise(p[0] * 0.35 + 17.0, p[1] * 0.35);
    let mut emissive: Rgb = [0.0; 3];
    let mut horizontal = false;
    let base: Rgb = match hit.surface {
        Surface::Asphalt => {
            horizontal = true;
            let k = 0.28 + 0.05 * grain() + 0.05 * blotch();
            [k, k, k * 1.04]
        }
        Surface::Marking => {
            horizontal = true;
            mul([0.86, 0.85, 0.8], 0.92 + 0.08 * grain())
        }
        Surface::Sidewalk => {
            horizontal = true;
            let tile =
                ((p[0].rem_euclid(1.0) < 0.05) || (p[1].rem_euclid(1.0) < 0.05)) as u8 as f32;
            mul([0.64, 0.61, 0.57], 0.95 + 0.08 * grain() - 0.12 * tile)
        }
        Surface::Curb => [0.74, 0.73, 0.7],
        Surface::Grass => mul([0.3, 0.46, 0.17], 0.8 + 0.3 * blotch() + 0.1 * grain()),
        Surface::Solid(material) => match material {
            Material::Facade {
                palette,
                lit_windows,
            } => {
                let [u, v] = hit.uv;
                let wall = FACADES[palette as usize % FACADES.len()];
                let in_window = hit.normal[2].abs() < 0.5
                    && v > 1.0
                    && u.rem_euclid(3.0) > 0.9
                    && u.rem_euclid(3.0) < 2.2
                    && v.rem_euclid(3.2) > 1.0
                    && v.rem_euclid(3.2) < 2.4;
                if in_window {
                    let cell = hash2(floor_i32(u / 3.0), floor_i32(v / 3.2));
                    if a.lit_windows && lit_windows && cell > 0.45 {
                        emissive = mul([1.0, 0.78, 0.42], 0.75);
                    }
                    mul([0.2, 0.25, 0.32], 0.8 + 0.4 * cell)
                } else if hit.normal[2] > 0.5 {
                    [0.35, 0.34, 0.33]
                } else {
                    mul(wall, 0.93 + 0.07 * grain())
                }
            }
            Material::Wall => mul([0.62, 0.6, 0.56], 0.9 + 0.1 * grain()),
            Material::Fence => {
                let slat = (hit.uv[0].rem_euclid(0.25) < 0.05) as u8 as f32;
                mul([0.42, 0.33, 0.24], 1.0 - 0.35 * slat)
            }
            Material::Metal => [0.42, 0.44, 0.47],
            Material::SignFace => [0.12, 0.3, 0.78],
            Material::Bark => [0.3, 0.22, 0.15],
            Material::Paint { palette } => {
                horizontal = hit.normal[2] > 0.5;
                mul(
                    PAINTS[palette as usize % PAINTS.len()],
                    0.95 + 0.05 * grain(),
                )
            }
            Material::Glass => [0.08, 0.1, 0.13],
            Material::Cloth { tone } => CLOTHES[tone as usize % CLOTHES.len()],
            Material::Skin => [0.76, 0.57, 0.45],
            Material::Housing => [0.09, 0.09, 0.08],
            Material::Lamp { colour, lit } => {
                let c = LAMPS[colour as usize % LAMPS.len()];
                if lit {
                    emissive = mul(c, 1.4);
                    mul(c, 0.5)
                } else {
                    mul(c, 0.12)
                }
            }
            Material::Foliage { tone } => {
                let n = value_noise(hit.uv[0] * 2.0, hit.uv[1] * 2.0);
                mul(FOLIAGE[tone as usize % FOLIAGE.len()], 0.75 + 0.5 * n)
            }
        },
        Surface::Sky => unreachable!("handled above"),
    };
    let lambert = dot(hit.normal, sun).max(0.0);
    // Sky light is weaker on vertical faces than on the ground.
    let sky_light = 0.75 + 0.25 * hit.normal[2].max(0.0);
    let light = add(
        mul(a.ambient, sky_light),
        mul(a.sun_colour, a.sun_intensity * lambert),
    );
    let mut c = add(modulate(base, light), emissive);
    if horizontal && a.wetness > 0.0 {
        // Wet ground darkens and mirrors the sky; puddles mirror it more.
        let puddle = ((value_noise(p[0] * 0.6, p[1] * 0.6) - 0.45) * 4.0).clamp(0.0, 1.0);
        let cos_view = (-dn[2]).clamp(0.0, 1.0);
        let fresnel = 0.05 + 0.95 * (1.0 - cos_view).powi(5);
        let reflect = sky_with([dn[0], dn[1], -dn[2]], a, sun, false);
        let k = a.wetness * (0.35 + 0.65 * puddle) * (0.3 + 0.7 * fresnel);
        c = add(mul(c, 1.0 - 0.45 * a.wetness), mul(reflect, k * 1.3));
    }
    let distance = hit.t * dot(d, d).sqrt();
    let fog = 1.0 - (-distance / a.visibility_m).exp();
    mul(mix(c, a.haze_colour, fog), a.exposure)
}

/// Slanted streaks of falling rain, drawn over the finished image.
fn draw_rain(out: &mut Frame, a: &Atmosphere, seed: u64) {
    let mut rng = Rng::new(seed ^ 0x5241_494E);
    let (w, h) = (out.width as i32, out.height as i32);
    let streaks = (a.rain * 220.0) as usize;
    let colour = [0.78, 0.8, 0.84];
    for _ in 0..streaks {
        let x0 = rng.range(-10.0, w as f64) as f32;
        let y0 = rng.range(-10.0, h as f64) as f32;
        let len = rng.range(5.0, 14.0) as i32;
        let alpha = rng.range(0.12, 0.32) as f32;
        for k in 0..len {
            let x = (x0 + k as f32 * 0.28) as i32;
            let y = y0 as i32 + k;
            if x < 0 || y < 0 || x >= w || y >= h {
                continue;
            }
            let i = ((y * w + x) * 3) as usize;
            for (value, target) in out.rgb[i..i + 3].iter_mut().zip(colour) {
                let v = *value as f32 / 255.0;
                *value = to_u8(v + (target - v) * alpha);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::carla::Weather;
    use crate::track::{Track, TrackConfig};

    fn world(seed: u64, cfg: &TrackConfig) -> World {
        let mut rng = Rng::new(seed);
        let track = Track::generate(cfg, 600.0, &mut rng);
        World::generate(track, &mut rng)
    }

    fn view(world: &World, s: f64) -> ViewPose {
        let (p, yaw) = world
            .track
            .point_at(s, world.track.config.right_lane_offset());
        ViewPose {
            x: p[0],
            y: p[1],
            yaw,
            track_s: s,
        }
    }

    #[test]
    fn road_depth_on_a_flat_straight_matches_the_pinhole_model() {
        let cfg = TrackConfig {
            straight_min: 300.0,
            straight_max: 300.0,
            ..TrackConfig::default()
        };
        let world = world(2, &cfg);
        let cam = CameraSpec::default();
        let mut renderer = Renderer::new(cam);
        let mut frame = Frame::new(cam.width, cam.height);
        renderer.render(
            &world,
            view(&world, 20.0),
            &Atmosphere::of(Weather::ClearNoon),
            0,
            &mut frame,
        );
        let mut checked = 0;
        for row in 0..cam.height {
            for col in 0..cam.width {
                let i = (row * cam.width + col) as usize;
                if matches!(frame.class[i], SceneClass::Road | SceneClass::RoadLine) {
                    let expected = cam
                        .ground_depth(col, row)
                        .expect("road pixels are below the horizon");
                    let got = frame.depth_m[i];
                    assert!(
                        (got - expected).abs() <= 0.01 * expected,
                        "({col}, {row}): {got} vs {expected}"
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked > 3000, "only {checked} road pixels");
    }

    #[test]
    fn without_colour_a_frame_keeps_its_depth_and_classes_and_is_black() {
        let world = world(7, &TrackConfig::default());
        let cam = CameraSpec::default();
        let mut renderer = Renderer::new(cam);
        let (mut shaded, mut plain) = (Frame::new(128, 128), Frame::new(128, 128));
        let turn_s = world.track.turns()[0].0;
        for (s, weather) in [
            (15.0, Weather::ClearNoon),
            (turn_s + 8.0, Weather::MidRainSunset),
        ] {
            let a = Atmosphere::of(weather);
            renderer.set_colour(true);
            renderer.render(&world, view(&world, s), &a, 3, &mut shaded);
            renderer.set_colour(false);
            renderer.render(&world, view(&world, s), &a, 3, &mut plain);
            assert_eq!(plain.depth_m, shaded.depth_m);
            assert_eq!(plain.class, shaded.class);
            assert!(plain.rgb.iter().all(|&v| v == 0));
            assert!(shaded.rgb.iter().any(|&v| v > 0));
        }
    }

    #[test]
    fn semantic_road_pixels_lie_on_the_road_and_weather_changes_only_rgb() {
        let world = world(7, &TrackConfig::default());
        let cam = CameraSpec::default();
        let mut renderer = Renderer::new(cam);
        let (mut clear, mut rain) = (Frame::new(128, 128), Frame::new(128, 128));
        let turn_s = world.track.turns()[0].0;
        for s in [15.0, turn_s - 10.0, turn_s + 8.0] {
            let pose = view(&world, s);
            renderer.render(
                &world,
                pose,
                &Atmosphere::of(Weather::ClearNoon),
                1,
                &mut clear,
            );
            renderer.render(
                &world,
                pose,
                &Atmosphere::of(Weather::MidRainSunset),
                1,
                &mut rain,
            );
            assert_eq!(
                clear.depth_m, rain.depth_m,
                "depth must not depend on weather"
            );
            assert_eq!(
                clear.class, rain.class,
                "semantics must not depend on weather"
            );
            let differing = clear
                .rgb
                .iter()
                .zip(&rain.rgb)
                .filter(|(a, b)| a.abs_diff(**b) > 40)
                .count();
            assert!(
                differing > clear.rgb.len() / 3,
                "MidRainSunset looks too much like ClearNoon"
            );

            // Back-project every road pixel to the ground and ask the track.
            let m = cam.mount;
            let (sy, cy) = pose.yaw.sin_cos();
            let cam_xy = [pose.x + m.x as f64 * cy, pose.y + m.x as f64 * sy];
            let pitch = (m.pitch_deg as f64).to_radians();
            let mut road = 0;
            for row in 0..cam.height {
                for col in 0..cam.width {
                    let i = (row * cam.width + col) as usize;
                    if clear.class[i] != SceneClass::Road {
                        continue;
                    }
                    let [_, u, v] = cam.ray_camera(col, row).map(|x| x as f64);
                    let t = clear.depth_m[i] as f64;
                    let fwd = t * (pitch.cos() + v * pitch.sin());
                    let right = t * u;
                    let p = [
                        cam_xy[0] + fwd * cy - right * sy,
                        cam_xy[1] + fwd * sy + right * cy,
                    ];
                    let local = world
                        .track
                        .locate(p, Some(s), 200.0)
                        .expect("road pixel off every segment");
                    assert!(
                        local.d.abs() <= world.track.config.half_road() + 0.05,
                        "({col}, {row}) at {local:?}"
                    );
                    road += 1;
                }
            }
            assert!(road > 2000);
        }
    }
}
