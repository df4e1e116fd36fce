//! Road users: vehicles ahead of the car in its lane and oncoming in the
//! other, vehicles parked at the curb of side streets, pedestrians on the
//! sidewalks and crossing the road. They are solids like the scenery, so
//! they appear in RGB, depth and semantics (CARLA 0.8's `Vehicles` 10 and
//! `Pedestrian` 4, or 0.9.14's `Car` 14 and `Pedestrian` 12), and they
//! occlude the road.
//!
//! Moving users follow the car's route (a lane of it, at a constant speed),
//! so they never meet each other; nothing is spawned inside anything else or
//! the car. The car brakes for what is ahead of it (its steering is not
//! affected, as in CARLA 0.8's `IsThereAnObstacleAhead`); collisions are
//! detected with the car's footprint.

use serde::{Deserialize, Serialize};

use crate::carla::SceneClass;
use crate::rng::Rng;
use crate::town::RoadPiece;
use crate::track::Track;
use crate::world::{Material, Shape, Solid, World};

/// How many road users, per kilometre of the car's route (parked vehicles:
/// per kilometre of side street). All zero (the default): no traffic.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrafficConfig {
    /// Vehicles ahead of the car in its own lane, driving slower than it.
    pub lead_vehicles_per_km: f64,
    /// Vehicles in the opposite lane, coming towards the car.
    pub oncoming_vehicles_per_km: f64,
    /// Vehicles parked at the curb of streets the route does not use.
    pub parked_vehicles_per_km: f64,
    /// Pedestrians walking along the sidewalks beside the route.
    pub pedestrians_per_km: f64,
    /// Pedestrians who cross the road in front of the car.
    pub crossings_per_km: f64,
    /// A traffic light at every junction of the route (`lights.rs`).
    pub traffic_lights: bool,
}

/// Vehicle footprint and height, metres (a mid-size sedan, as the car).
pub const VEHICLE_LENGTH_M: f64 = 4.6;
pub const VEHICLE_WIDTH_M: f64 = 1.85;
/// Pedestrian footprint, metres.
const PEDESTRIAN_HALF: [f64; 2] = [0.2, 0.25];
const PEDESTRIAN_HEIGHT_M: f64 = 1.75;
/// Walking speed, m/s (a typical adult pace).
pub const WALK_SPEED: f64 = 1.4;
/// Speeds of the lead and oncoming vehicles, m/s: below the car's curve
/// speed in the tightest junction turn (about 4.9 m/s), so a lead vehicle
/// never leaves the car behind and the car keeps catching up with it.
pub const LEAD_SPEED: f64 = 4.5;
pub const ONCOMING_SPEED: f64 = 6.0;
/// Nearest spacing of vehicles in one lane, and clearance from the car's
/// start, metres (bumper to bumper plus a car length).
pub const MIN_SPACING_M: f64 = 12.0;
/// A crossing pedestrian steps off the curb when the car is this far away
/// along the route, metres: from the far sidewalk they reach the car's
/// path in about 4 s, when a car at 7 m/s is still more than its stopping
/// distance away, so the car can always stop for them.
pub const CROSSING_TRIGGER_M: f64 = 45.0;
/// Braking for an obstacle: the car stops within its stopping distance at
/// this deceleration plus a margin (ours: CARLA 0.8 casts three rays from
/// 2.5 m ahead, 1 m apart, `max(50, Speed^2)` long in units the stored
/// source leaves ambiguous).
pub const BRAKE_DECEL: f64 = 3.0;
pub const BRAKE_MARGIN_M: f64 = 4.0;
/// Half-width of the corridor checked ahead, metres: CARLA's side rays sit
/// 100 cm either side of the centre ray (`IsThereAnObstacleAhead`).
pub const CORRIDOR_HALF_M: f64 = 1.0;

impl TrafficConfig {
    /// The road users of `configs/quick/datagen.toml` and
    /// `configs/paper/datagen.toml`, for tests and benches that drive in
    /// the shipped town's traffic.
    pub fn shipped_town() -> TrafficConfig {
        TrafficConfig {
            lead_vehicles_per_km: 2.0,
            oncoming_vehicles_per_km: 10.0,
            parked_vehicles_per_km: 10.0,
            pedestrians_per_km: 30.0,
            crossings_per_km: 2.0,
            traffic_lights: true,
        }
    }

    pub fn is_empty(&self) -> bool {
        *self == TrafficConfig::default()
    }

    /// Checks that the densities can be placed; names the field.
    pub fn validate(&self) -> Result<(), String> {
        let max_vehicles = 1000.0 / MIN_SPACING_M;
        let max_walkers = 1000.0 / 2.0;
        for (name, v, max) in [
            (
                "lead_vehicles_per_km",
                self.lead_vehicles_per_km,
                max_vehicles,
            ),
            (
                "oncoming_vehicles_per_km",
                self.oncoming_vehicles_per_km,
                max_vehicles,
            ),
            (
                "parked_vehicles_per_km",
                self.parked_vehicles_per_km,
                2.0 * max_vehicles,
            ),
            ("pedestrians_per_km", self.pedestrians_per_km, max_walkers),
            (
                "crossings_per_km",
                self.crossings_per_km,
                1000.0 / (2.0 * CROSSING_TRIGGER_M),
            ),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(format!("{name} must be zero or positive, got {v}"));
            }
            if v > max {
                return Err(format!(
                    "{name} = {v} cannot be placed: at most {max:.1} fit in a kilometre \
                     without spawning inside each other"
                ));
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum UserKind {
    Vehicle,
    Pedestrian,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Motion {
    /// Along the route at arc length `s`, offset `d`, at `speed` (negative:
    /// against the route).
    Route { s: f64, d: f64, speed: f64 },
    /// Crossing the route at arc length `s`: offset `d` goes from `from` to
    /// `to` once the car comes within [`CROSSING_TRIGGER_M`].
    Crossing { s: f64, d: f64, to: f64 },
    /// Standing still at a pose.
    Parked { x: f64, y: f64, yaw: f64 },
}

/// One road user.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoadUser {
    pub kind: UserKind,
    motion: Motion,
    palette: u8,
}

/// Footprint of a road user or the car: centre, yaw and half extents.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    pub centre: [f64; 2],
    pub yaw: f64,
    pub half: [f64; 2],
}

impl Footprint {
    fn corners(&self) -> [[f64; 2]; 4] {
        let (s, c) = self.yaw.sin_cos();
        let [a, b] = self.half;
        [[a, b], [a, -b], [-a, -b], [-a, b]].map(|[u, v]| {
            [
                self.centre[0] + u * c - v * s,
                self.centre[1] + u * s + v * c,
            ]
        })
    }

    /// Whether two footprints overlap (separating axes).
    pub fn overlaps(&self, other: &Footprint) -> bool {
        let (ca, cb) = (self.corners(), other.corners());
        for yaw in [self.yaw, other.yaw] {
            for axis in [[yaw.cos(), yaw.sin()], [-yaw.sin(), yaw.cos()]] {
                let project = |pts: &[[f64; 2]; 4]| {
                    pts.iter()
                        .map(|p| p[0] * axis[0] + p[1] * axis[1])
                        .fold((f64::MAX, f64::MIN), |(lo, hi), x| (lo.min(x), hi.max(x)))
                };
                let ((a0, a1), (b0, b1)) = (project(&ca), project(&cb));
                if a1 < b0 || b1 < a0 {
                    return false;
                }
            }
        }
        true
    }

    /// The footprint grown by `margin` on every side.
    pub fn grown(&self, margin: f64) -> Footprint {
        Footprint {
            half: [self.half[0] + margin, self.half[1] + margin],
            ..*self
        }
    }
}

/// A vehicle's footprint at a pose.
pub fn vehicle_footprint(x: f64, y: f64, yaw: f64) -> Footprint {
    Footprint {
        centre: [x, y],
        yaw,
        half: [VEHICLE_LENGTH_M / 2.0, VEHICLE_WIDTH_M / 2.0],
    }
}

impl RoadUser {
    /// Pose on the ground: (x, y, yaw).
    fn pose(&self, track: &Track) -> (f64, f64, f64) {
        match self.motion {
            Motion::Route { s, d, speed } => {
                let (p, yaw) = track.point_at(s, d);
                let yaw = if speed < 0.0 {
                    yaw + std::f64::consts::PI
                } else {
                    yaw
                };
                (p[0], p[1], yaw)
            }
            Motion::Crossing { s, d, to } => {
                let (p, yaw) = track.point_at(s, d);
                let side = if to > d { 1.0 } else { -1.0 };
                (p[0], p[1], yaw + side * std::f64::consts::FRAC_PI_2)
            }
            Motion::Parked { x, y, yaw } => (x, y, yaw),
        }
    }

    pub fn footprint(&self, track: &Track) -> Footprint {
        let (x, y, yaw) = self.pose(track);
        match self.kind {
            UserKind::Vehicle => vehicle_footprint(x, y, yaw),
            UserKind::Pedestrian => Footprint {
                centre: [x, y],
                yaw,
                half: PEDESTRIAN_HALF,
            },
        }
    }

    /// The solids that draw it.
    fn solids(&self, track: &Track, out: &mut Vec<Solid>) {
        let (x, y, yaw) = self.pose(track);
        match self.kind {
            UserKind::Vehicle => {
                let paint = Material::Paint {
                    palette: self.palette,
                };
                out.push(Solid {
                    shape: Shape::Box {
                        centre: [x, y, 0.7],
                        half: [VEHICLE_LENGTH_M / 2.0, VEHICLE_WIDTH_M / 2.0, 0.4],
                        yaw,
                    },
                    class: SceneClass::Vehicle,
                    material: paint,
                });
                let (s, c) = yaw.sin_cos();
                out.push(Solid {
                    shape: Shape::Box {
                        centre: [x - 0.3 * c, y - 0.3 * s, 1.35],
                        half: [1.15, VEHICLE_WIDTH_M / 2.0 - 0.1, 0.25],
                        yaw,
                    },
                    class: SceneClass::Vehicle,
                    material: Material::Glass,
                });
            }
            UserKind::Pedestrian => {
                let base = match track.locate([x, y], None, 0.0) {
                    Some(l) if l.d.abs() > track.config.half_road() => track.config.curb_height,
                    _ => 0.0,
                };
                let body = PEDESTRIAN_HEIGHT_M - 0.25;
                out.push(Solid {
                    shape: Shape::Box {
                        centre: [x, y, base + body / 2.0],
                        half: [PEDESTRIAN_HALF[0], PEDESTRIAN_HALF[1], body / 2.0],
                        yaw,
                    },
                    class: SceneClass::Pedestrian,
                    material: Material::Cloth { tone: self.palette },
                });
                out.push(Solid {
                    shape: Shape::Sphere {
                        centre: [x, y, base + body + 0.12],
                        radius: 0.12,
                    },
                    class: SceneClass::Pedestrian,
                    material: Material::Skin,
                });
            }
        }
    }
}

/// Every road user of one drive.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Traffic {
    pub users: Vec<RoadUser>,
}

/// How many of `per_km` fall on `length_m`, rounded from a uniform draw.
fn count(per_km: f64, length_m: f64, rng: &mut Rng) -> usize {
    let expected = per_km * length_m / 1000.0;
    (expected + rng.uniform()).floor() as usize
}

impl Traffic {
    /// Spawns the road users of `cfg` around a car starting at route arc
    /// length `start_s` with footprint `ego` (nothing overlaps it or each other).
    pub fn spawn(
        world: &World,
        cfg: &TrafficConfig,
        start_s: f64,
        ego: Footprint,
        rng: &mut Rng,
    ) -> Traffic {
        let mut traffic = Traffic::default();
        if cfg.is_empty() {
            return traffic;
        }
        let track = &world.track;
        let tc = &track.config;
        let lane = tc.right_lane_offset();
        let length = track.length();
        let ahead = (length - start_s - 20.0).max(0.0);
        let mut placed: Vec<Footprint> = vec![ego.grown(1.0)];
        let try_add = |user: RoadUser, placed: &mut Vec<Footprint>, users: &mut Vec<RoadUser>| {
            let f = user.footprint(track);
            if placed.iter().all(|p| !p.overlaps(&f.grown(0.3))) {
                placed.push(f);
                users.push(user);
            }
        };
        // Lead vehicles in the car's lane, spaced at least MIN_SPACING_M,
        // the first a car length clear of the car.
        let lead = count(cfg.lead_vehicles_per_km, ahead, rng);
        let mut slots = lane_slots(lead, start_s + MIN_SPACING_M, start_s + ahead, rng);
        for s in slots.drain(..) {
            let user = RoadUser {
                kind: UserKind::Vehicle,
                motion: Motion::Route {
                    s,
                    d: lane,
                    speed: LEAD_SPEED,
                },
                palette: rng.below(8) as u8,
            };
            try_add(user, &mut placed, &mut traffic.users);
        }
        // Oncoming vehicles over the whole route (they come towards the car).
        let oncoming = count(cfg.oncoming_vehicles_per_km, length, rng);
        for s in lane_slots(oncoming, 10.0, length - 10.0, rng) {
            let user = RoadUser {
                kind: UserKind::Vehicle,
                motion: Motion::Route {
                    s,
                    d: -lane,
                    speed: -ONCOMING_SPEED,
                },
                palette: rng.below(8) as u8,
            };
            try_add(user, &mut placed, &mut traffic.users);
        }
        // Pedestrians on both sidewalks, walking either way.
        let walk_d = tc.half_road() + tc.sidewalk_width * 0.45;
        for _ in 0..count(cfg.pedestrians_per_km, length, rng) {
            let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
            let dir = if rng.chance(0.5) { 1.0 } else { -1.0 };
            let user = RoadUser {
                kind: UserKind::Pedestrian,
                motion: Motion::Route {
                    s: rng.range(0.0, length),
                    d: side * walk_d,
                    speed: dir * WALK_SPEED,
                },
                palette: rng.below(6) as u8,
            };
            try_add(user, &mut placed, &mut traffic.users);
        }
        // Crossings ahead of the car, outside junctions.
        for _ in 0..count(cfg.crossings_per_km, ahead, rng) {
            let s = rng.range(
                start_s + CROSSING_TRIGGER_M + 5.0,
                (start_s + ahead).max(start_s + CROSSING_TRIGGER_M + 6.0),
            );
            if world
                .junctions
                .iter()
                .any(|j| s > j.s_entry - 5.0 && s < j.s_exit + 5.0)
            {
                continue;
            }
            let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
            let user = RoadUser {
                kind: UserKind::Pedestrian,
                motion: Motion::Crossing {
                    s,
                    d: side * walk_d,
                    to: -side * walk_d,
                },
                palette: rng.below(6) as u8,
            };
            try_add(user, &mut placed, &mut traffic.users);
        }
        // Parked vehicles at the curbs of streets the route never uses.
        if let Some(town) = &world.town {
            for piece in &town.pieces {
                let RoadPiece::Street(seg) = piece else {
                    continue;
                };
                if seg.curvature != 0.0 {
                    continue;
                }
                for side in [-1.0, 1.0] {
                    for _ in 0..count(cfg.parked_vehicles_per_km, seg.length, rng) {
                        let u = rng.range(
                            VEHICLE_LENGTH_M,
                            (seg.length - VEHICLE_LENGTH_M).max(VEHICLE_LENGTH_M + 0.1),
                        );
                        let d = side * (tc.half_road() - VEHICLE_WIDTH_M / 2.0 - 0.25);
                        let ([x, y], yaw) = seg.pose_at(u);
                        let (x, y) = (x - d * yaw.sin(), y + d * yaw.cos());
                        let f = vehicle_footprint(x, y, yaw);
                        let on_route = f.corners().iter().any(|c| {
                            track
                                .locate(*c, None, 0.0)
                                .is_some_and(|l| l.d.abs() < tc.half_road() + 0.5)
                        });
                        if on_route {
                            continue;
                        }
                        let user = RoadUser {
                            kind: UserKind::Vehicle,
                            motion: Motion::Parked {
                                x,
                                y,
                                yaw: if side > 0.0 {
                                    yaw
                                } else {
                                    yaw + std::f64::consts::PI
                                },
                            },
                            palette: rng.below(8) as u8,
                        };
                        try_add(user, &mut placed, &mut traffic.users);
                    }
                }
            }
        }
        traffic
    }

    /// Advances every user by `dt` seconds; the car is at route arc length
    /// `ego_s` with footprint `car`. A user with the car right ahead of it
    /// waits (where the route comes back on itself, a lead vehicle can come
    /// up behind the car; a crossing pedestrian can meet a car that stopped
    /// on the crossing).
    pub fn step(&mut self, track: &Track, dt: f64, ego_s: f64, car: Footprint) {
        let length = track.length();
        for i in 0..self.users.len() {
            let user = self.users[i];
            let f = user.footprint(track);
            let reach = match (user.kind, user.motion) {
                (UserKind::Vehicle, Motion::Route { speed, .. }) => {
                    speed * speed / (2.0 * BRAKE_DECEL) + BRAKE_MARGIN_M
                }
                _ => 1.0,
            };
            if in_corridor(f, &car, reach) {
                continue;
            }
            match &mut self.users[i].motion {
                Motion::Route { s, speed, .. } => {
                    *s = (*s + *speed * dt).clamp(0.0, length);
                }
                Motion::Crossing { s, d, to } => {
                    if *s - ego_s < CROSSING_TRIGGER_M {
                        let step = WALK_SPEED * dt;
                        *d = if *to > *d {
                            (*d + step).min(*to)
                        } else {
                            (*d - step).max(*to)
                        };
                    }
                }
                Motion::Parked { .. } => {}
            }
        }
        // Vehicles that reached either end of the route leave it.
        self.users.retain(|u| match u.motion {
            Motion::Route { s, .. } => u.kind == UserKind::Pedestrian || (s > 0.0 && s < length),
            _ => true,
        });
    }

    /// The solids that draw every user, into `out` (cleared first).
    pub fn solids(&self, track: &Track, out: &mut Vec<Solid>) {
        out.clear();
        for user in &self.users {
            user.solids(track, out);
        }
    }

    /// Whether something is in the corridor ahead of the car within its
    /// stopping distance (CARLA 0.8 stops for it; steering is unaffected).
    /// `ego_s` is the car's route arc length: a vehicle ahead in the car's
    /// own lane counts even where the lane bends out of the straight
    /// corridor (in a junction turn), as a driver looks along the lane.
    pub fn obstacle_ahead(&self, track: &Track, car: Footprint, speed: f64, ego_s: f64) -> bool {
        let reach = speed * speed / (2.0 * BRAKE_DECEL) + BRAKE_MARGIN_M;
        let in_lane_ahead = self.users.iter().any(|user| match user.motion {
            Motion::Route { s, d, .. } if d > 0.0 && d < track.config.half_road() => {
                let gap = s - ego_s - VEHICLE_LENGTH_M;
                gap > -VEHICLE_LENGTH_M && gap < reach
            }
            _ => false,
        });
        in_lane_ahead
            || self
                .users
                .iter()
                .any(|user| in_corridor(car, &user.footprint(track), reach))
    }

    /// The kind of the first user the car's footprint overlaps, if any.
    pub fn collision(&self, track: &Track, car: Footprint) -> Option<UserKind> {
        self.users
            .iter()
            .find(|u| u.footprint(track).overlaps(&car))
            .map(|u| u.kind)
    }
}

/// Whether `other` is in the corridor ahead of `from` (heading along its
/// yaw), closer than `reach` to its front: CARLA's three rays, as a strip.
fn in_corridor(from: Footprint, other: &Footprint, reach: f64) -> bool {
    let (s, c) = from.yaw.sin_cos();
    // The other's extent along and across `from`'s heading.
    let (ds, dc) = (other.yaw - from.yaw).sin_cos();
    let along = (other.half[0] * dc).abs() + (other.half[1] * ds).abs();
    let across = (other.half[0] * ds).abs() + (other.half[1] * dc).abs();
    let (dx, dy) = (
        other.centre[0] - from.centre[0],
        other.centre[1] - from.centre[1],
    );
    let gap = dx * c + dy * s - from.half[0] - along;
    let lateral = (-dx * s + dy * c).abs() - across;
    gap > -2.0 * along && gap < reach && lateral < CORRIDOR_HALF_M
}

/// `n` arc lengths in `[from, to]` at least [`MIN_SPACING_M`] apart.
fn lane_slots(n: usize, from: f64, to: f64, rng: &mut Rng) -> Vec<f64> {
    let room = to - from - n.saturating_sub(1) as f64 * MIN_SPACING_M;
    if n == 0 || room <= 0.0 {
        return Vec::new();
    }
    let mut gaps: Vec<f64> = (0..n).map(|_| rng.uniform() * room).collect();
    gaps.sort_by(f64::total_cmp);
    gaps.iter()
        .enumerate()
        .map(|(i, g)| from + g + i as f64 * MIN_SPACING_M)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::carla::{TagSet, Weather};
    use crate::sim::{Scenario, SimConfig, Simulator, WorldKind};

    fn dense() -> TrafficConfig {
        TrafficConfig {
            lead_vehicles_per_km: 10.0,
            oncoming_vehicles_per_km: 20.0,
            parked_vehicles_per_km: 20.0,
            pedestrians_per_km: 60.0,
            crossings_per_km: 8.0,
            traffic_lights: true,
        }
    }

    fn sim(seed: u64, traffic: TrafficConfig) -> Simulator {
        let cfg = SimConfig {
            world: WorldKind::Town,
            traffic,
            ..SimConfig::default()
        };
        cfg.validate().unwrap();
        let scenario = Scenario {
            world_seed: seed,
            track_length_m: 800.0,
            start_s: 20.0,
            start_offset_m: 0.0,
            start_speed: 6.0,
        };
        Simulator::new(cfg, Weather::ClearNoon, scenario)
    }

    #[test]
    fn nobody_spawns_inside_anybody_or_the_car() {
        for seed in 0..8 {
            let sim = sim(seed, dense());
            let users = &sim.traffic().users;
            assert!(users.len() > 40, "seed {seed}: {} users", users.len());
            let kinds = |k: UserKind| users.iter().filter(|u| u.kind == k).count();
            assert!(kinds(UserKind::Vehicle) > 10 && kinds(UserKind::Pedestrian) > 20);
            let track = &sim.world().track;
            let feet: Vec<Footprint> = users.iter().map(|u| u.footprint(track)).collect();
            for (i, a) in feet.iter().enumerate() {
                assert!(
                    !a.overlaps(&sim.footprint()),
                    "seed {seed}: {:?} on the car",
                    users[i]
                );
                for (j, b) in feet.iter().enumerate().skip(i + 1) {
                    assert!(
                        !a.overlaps(b),
                        "seed {seed}: {:?} and {:?}",
                        users[i],
                        users[j]
                    );
                }
            }
        }
    }

    #[test]
    fn the_expert_brakes_for_road_users_and_never_hits_one() {
        let mut braked = 0;
        for seed in 0..4 {
            let mut sim = sim(seed, dense());
            loop {
                let report = sim.step(sim.expert_steer());
                assert_eq!(
                    report.collision, None,
                    "seed {seed} at s {:.1}",
                    report.lane.s
                );
                braked += report.obstacle_ahead as u32;
                if report.end_of_road || sim.steps() > 1500 {
                    break;
                }
            }
        }
        assert!(braked > 20, "braked {braked} steps");
    }

    #[test]
    fn collisions_are_detected_with_the_cars_footprint() {
        let sim = sim(2, TrafficConfig::default());
        let track = &sim.world().track;
        let car = sim.footprint();
        let (s, c) = car.yaw.sin_cos();
        let beside = |right: f64, kind: UserKind| RoadUser {
            kind,
            motion: Motion::Parked {
                x: car.centre[0] - right * s,
                y: car.centre[1] + right * c,
                yaw: car.yaw,
            },
            palette: 0,
        };
        // A vehicle 1.8 m to the side overlaps the 1.85 m wide car; 1.9 m does not.
        let touching = Traffic {
            users: vec![beside(1.8, UserKind::Vehicle)],
        };
        assert_eq!(touching.collision(track, car), Some(UserKind::Vehicle));
        let clear = Traffic {
            users: vec![beside(1.9, UserKind::Vehicle)],
        };
        assert_eq!(clear.collision(track, car), None);
        // A pedestrian 0.9 m to the side: 0.925 + 0.25 > 0.9.
        let walker = Traffic {
            users: vec![beside(-0.9, UserKind::Pedestrian)],
        };
        assert_eq!(walker.collision(track, car), Some(UserKind::Pedestrian));
    }

    #[test]
    fn road_users_are_drawn_with_carla_tags_and_occlude_the_road() {
        let cfg = TrafficConfig {
            lead_vehicles_per_km: 30.0,
            pedestrians_per_km: 100.0,
            ..TrafficConfig::default()
        };
        let (mut vehicles, mut pedestrians) = (0, 0);
        for seed in 0..6 {
            // The same start pose with and without traffic.
            let mut with = sim(seed, cfg.clone());
            let mut without = sim(seed, TrafficConfig::default());
            let (a, b) = (with.observe().clone(), without.observe().clone());
            let tags = a.tags(TagSet::Carla08);
            for (i, &t) in tags.iter().enumerate() {
                if t == 10 || t == 4 {
                    // Something in front of what was there without traffic.
                    assert!(a.depth_m[i] <= b.depth_m[i] + 1e-3);
                }
                vehicles += (t == 10) as usize;
                pedestrians += (t == 4) as usize;
            }
            let tags14 = a.tags(TagSet::Carla0914);
            assert_eq!(
                tags.iter().filter(|&&t| t == 10).count(),
                tags14.iter().filter(|&&t| t == 14).count()
            );
        }
        assert!(
            vehicles > 200 && pedestrians > 20,
            "{vehicles} vehicle, {pedestrians} pedestrian pixels"
        );
    }

    #[test]
    fn too_dense_traffic_is_refused_naming_the_field() {
        let cfg = TrafficConfig {
            lead_vehicles_per_km: 500.0,
            ..TrafficConfig::default()
        };
        let msg = cfg.validate().unwrap_err();
        assert!(
            msg.starts_with("lead_vehicles_per_km ") && msg.contains("cannot be placed"),
            "{msg}"
        );
    }
}
