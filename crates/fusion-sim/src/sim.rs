//! The simulator's step API: `reset`, `observe`, `step`, as a CARLA client
//! sees a server. `datagen` records the expert through it and `evaluate`
//! drives a trained model through it in closed loop.

use serde::{Deserialize, Serialize};

use crate::autopilot::{Autopilot, AutopilotSteer};
use crate::camera::CameraSpec;
use crate::carla::Weather;
use crate::expert::{pure_pursuit, ExpertConfig, ExpertKind, NoiseConfig, NoiseInjector};
use crate::frame::Frame;
use crate::lights::TrafficLights;
use crate::render::{Renderer, ViewPose};
use crate::rng::Rng;
use crate::town::{RerouteLength, Route, Town, TownConfig};
use crate::track::{Track, TrackConfig, Turn};
use crate::traffic::{Footprint, Traffic, TrafficConfig, UserKind};
use crate::vehicle::{Pedals, VehicleConfig, VehicleState};
use crate::weather::Atmosphere;
use crate::world::World;

/// Random stream of the road users of a drive.
const TRAFFIC_STREAM: u64 = 0x7472_6166_6669_6300;
/// Stream of a re-routed drive's later exits, road users and lights.
const REROUTE_STREAM: u64 = 0x7265_726f_7574_6500;

/// Everything that shapes a simulated drive except the weather and the seed.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Which world the drives go through (left out of a serialised config
    /// when it is the staircase, so configs written before the town existed
    /// read back the same).
    #[serde(skip_serializing_if = "is_default")]
    pub world: WorldKind,
    pub camera: CameraSpec,
    /// The street cross-section (both worlds) and the staircase's shape.
    pub track: TrackConfig,
    /// The town's grid (only read when `world = "town"`).
    #[serde(skip_serializing_if = "is_default")]
    pub town: TownConfig,
    pub vehicle: VehicleConfig,
    pub expert: ExpertConfig,
    /// Road users (none by default).
    #[serde(skip_serializing_if = "is_default")]
    pub traffic: TrafficConfig,
}

/// The built-in worlds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WorldKind {
    /// One road of straights and 90-degree curves climbing like a staircase
    /// (`track.rs`): no junctions.
    #[default]
    Staircase,
    /// A Town01-like grid with T- and four-way junctions and routes that
    /// pick their exits at random (`town.rs`).
    Town,
}

pub(crate) fn is_default<T: Default + PartialEq>(value: &T) -> bool {
    *value == T::default()
}

impl SimConfig {
    pub fn validate(&self) -> Result<(), String> {
        let c = &self.camera;
        if c.width == 0 {
            return Err("camera.width must be positive, got 0".into());
        }
        if c.height == 0 {
            return Err("camera.height must be positive, got 0".into());
        }
        if !(c.fov_deg > 1.0 && c.fov_deg < 179.0) {
            return Err(format!(
                "camera.fov_deg must be in (1, 179), got {}",
                c.fov_deg
            ));
        }
        if c.mount.z as f64 <= self.track.curb_height || !c.mount.z.is_finite() {
            return Err(format!(
                "camera.mount.z must be above the curb, got {}",
                c.mount.z
            ));
        }
        self.track.validate().map_err(|e| format!("track.{e}"))?;
        if self.world == WorldKind::Town {
            self.town
                .validate(&self.track)
                .map_err(|e| format!("town.{e}"))?;
        }
        self.vehicle
            .validate()
            .map_err(|e| format!("vehicle.{e}"))?;
        self.traffic
            .validate()
            .map_err(|e| format!("traffic.{e}"))?;
        Ok(())
    }
}

/// Where a drive starts: which generated town, and where on its road.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Seed of the town (road and scenery).
    pub world_seed: u64,
    /// Minimum road length to generate, metres.
    pub track_length_m: f64,
    /// Start arc length along the road, metres.
    pub start_s: f64,
    /// Start offset from the right lane's centre (positive right), metres.
    pub start_offset_m: f64,
    /// Start speed, m/s.
    pub start_speed: f64,
}

/// How the car sits in its lane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LaneStatus {
    /// Arc length along the road, metres.
    pub s: f64,
    /// Offset of the car centre from the right lane's centre, positive right, metres.
    pub lateral_offset_m: f64,
    /// Car heading minus road heading, degrees, positive right.
    pub heading_error_deg: f64,
    /// The car's centre is outside its lane.
    pub lane_departure: bool,
    /// A side of the car is over a curb.
    pub curb_contact: bool,
}

/// Result of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    pub pedals: Pedals,
    pub lane: LaneStatus,
    /// The car reached the end of the generated road.
    pub end_of_road: bool,
    /// The car braked for a road user ahead.
    pub obstacle_ahead: bool,
    /// The road user the car's footprint overlaps after the step, if any.
    pub collision: Option<UserKind>,
    /// The car stopped (or kept stopping) for a light that is not green.
    pub stopped_for_light: bool,
    /// The car's front crossed a stop line while its light was red.
    pub ran_red_light: bool,
}

/// One simulated car in one generated town.
pub struct Simulator {
    cfg: SimConfig,
    weather: Weather,
    atmosphere: Atmosphere,
    world: World,
    renderer: Renderer,
    car: VehicleState,
    s: f64,
    steps: u64,
    scenario: Scenario,
    frame: Frame,
    autopilot: Autopilot,
    traffic: Traffic,
    lights: TrafficLights,
}

impl Simulator {
    /// A simulator at `scenario`'s start. `cfg` must have passed [`SimConfig::validate`].
    pub fn new(cfg: SimConfig, weather: Weather, scenario: Scenario) -> Simulator {
        let renderer = Renderer::new(cfg.camera);
        let frame = Frame::new(cfg.camera.width, cfg.camera.height);
        let world = Self::build_world(&cfg, &scenario);
        let mut sim = Simulator {
            atmosphere: Atmosphere::of(weather),
            weather,
            world,
            renderer,
            car: VehicleState {
                x: 0.0,
                y: 0.0,
                yaw: 0.0,
                speed: 0.0,
                steer: 0.0,
            },
            s: 0.0,
            steps: 0,
            scenario,
            frame,
            cfg,
            autopilot: Autopilot::default(),
            traffic: Traffic::default(),
            lights: TrafficLights::default(),
        };
        sim.place_car();
        sim
    }

    fn build_world(cfg: &SimConfig, scenario: &Scenario) -> World {
        build_world(cfg, scenario.world_seed, scenario.track_length_m)
    }

    fn place_car(&mut self) {
        let sc = self.scenario;
        let offset = self.cfg.track.right_lane_offset() + sc.start_offset_m;
        let (p, yaw) = self.world.track.point_at(sc.start_s, offset);
        self.car = VehicleState {
            x: p[0],
            y: p[1],
            yaw,
            speed: sc.start_speed,
            steer: 0.0,
        };
        self.s = sc.start_s;
        self.steps = 0;
        // Road users depend on the start, so that none is spawned on the car.
        let mut rng = Rng::derive(sc.world_seed ^ TRAFFIC_STREAM, sc.start_s.to_bits());
        self.plan_along_route(&mut rng);
        self.lights = if self.cfg.traffic.traffic_lights {
            TrafficLights::place(&self.world, &mut rng)
        } else {
            TrafficLights::default()
        };
        self.redraw_dynamic();
    }

    /// The autopilot's plan from the car's arc length on, and road users
    /// spawned along the route ahead of the car (clear of it).
    fn plan_along_route(&mut self, rng: &mut Rng) {
        self.autopilot = Autopilot::new(&self.world, self.s);
        self.autopilot.update(&self.world, &self.car, self.s);
        self.traffic = Traffic::spawn(
            &self.world,
            &self.cfg.traffic,
            self.s,
            self.footprint(),
            rng,
        );
    }

    /// Seconds since the drive started.
    pub fn time_s(&self) -> f64 {
        self.steps as f64 * self.cfg.vehicle.dt_s
    }

    fn redraw_dynamic(&mut self) {
        let t = self.time_s();
        self.traffic
            .solids(&self.world.track, &mut self.world.dynamic);
        self.lights
            .solids(&self.world.track, t, &mut self.world.dynamic);
    }

    /// The traffic lights of this drive.
    pub fn lights(&self) -> &TrafficLights {
        &self.lights
    }

    /// Route arc length of the car's front.
    fn front_s(&self) -> f64 {
        self.s + self.cfg.vehicle.length_m / 2.0
    }

    /// The car's footprint now.
    pub fn footprint(&self) -> Footprint {
        Footprint {
            centre: [self.car.x, self.car.y],
            yaw: self.car.yaw,
            half: [
                self.cfg.vehicle.length_m / 2.0,
                self.cfg.vehicle.width_m / 2.0,
            ],
        }
    }

    /// The road users of this drive.
    pub fn traffic(&self) -> &Traffic {
        &self.traffic
    }

    /// Starts a new drive: a new town when the world seed or length changed.
    pub fn reset(&mut self, scenario: Scenario) {
        if scenario.world_seed != self.scenario.world_seed
            || scenario.track_length_m != self.scenario.track_length_m
        {
            self.world = Self::build_world(&self.cfg, &scenario);
        }
        self.scenario = scenario;
        self.place_car();
    }

    /// Continues the drive from the street the car took out of the route's
    /// junction `index` (heading `k_out`, in the town's +x, +y, -x, -y
    /// order) instead of the route's exit: the route becomes
    /// [`Town::reroute`]'s (its later exits drawn from a stream of the
    /// world seed, the junction and the street), the autopilot plans along
    /// it, the lights of the later junctions are placed anew and the road
    /// users are spawned along it ahead of the car (they lie along the
    /// route, as at the start). The car, its arc length and the scenery
    /// stay. False (nothing changed) on the staircase or when `k_out` is
    /// not a legal exit of that junction.
    pub fn reroute(&mut self, index: usize, k_out: usize, turns: RerouteLength) -> bool {
        let Some(town) = self.world.town.as_ref() else {
            return false;
        };
        let route = Route {
            track: self.world.track.clone(),
            junctions: self.world.junctions.clone(),
        };
        let stream = (index as u64) << 2 | k_out as u64;
        let mut rng = Rng::derive(self.scenario.world_seed ^ REROUTE_STREAM, stream);
        let Some(new) = town.reroute(&route, index, k_out, turns, &mut rng) else {
            return false;
        };
        self.world.track = new.track;
        self.world.junctions = new.junctions;
        let lane = self.lane_status();
        if lane.lateral_offset_m.is_finite() {
            self.s = lane.s;
        }
        self.plan_along_route(&mut rng);
        if self.cfg.traffic.traffic_lights {
            let fresh = TrafficLights::place(&self.world, &mut rng);
            let kept = self.lights.lights.iter().take(index + 1).copied();
            let later = fresh.lights.into_iter().skip(index + 1);
            self.lights.lights = kept.chain(later).collect();
        }
        self.redraw_dynamic();
        true
    }

    pub fn set_weather(&mut self, weather: Weather) {
        self.weather = weather;
        self.atmosphere = Atmosphere::of(weather);
    }

    pub fn weather(&self) -> Weather {
        self.weather
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    pub fn track(&self) -> &Track {
        &self.world.track
    }

    pub fn car(&self) -> &VehicleState {
        &self.car
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Whether [`Simulator::observe`] shades the RGB image (the default;
    /// [`Renderer::set_colour`]).
    pub fn set_colour(&mut self, colour: bool) {
        self.renderer.set_colour(colour);
    }

    /// Renders the camera at the current pose.
    pub fn observe(&mut self) -> &Frame {
        let pose = ViewPose {
            x: self.car.x,
            y: self.car.y,
            yaw: self.car.yaw,
            track_s: self.s,
        };
        // Rain streaks differ per frame but are reproducible per drive.
        let noise_seed = self
            .scenario
            .world_seed
            .wrapping_mul(0x9E37_79B9)
            .wrapping_add(self.steps);
        self.renderer.render(
            &self.world,
            pose,
            &self.atmosphere,
            noise_seed,
            &mut self.frame,
        );
        &self.frame
    }

    /// What the expert would steer now (normalised, positive right).
    pub fn expert_steer(&self) -> f64 {
        match self.cfg.expert.kind {
            ExpertKind::PurePursuit => pure_pursuit(
                &self.world.track,
                &self.car,
                self.s,
                &self.cfg.vehicle,
                &self.cfg.expert,
            ),
            ExpertKind::Autopilot => self.autopilot_steer().steer,
        }
    }

    /// What CARLA 0.8's autopilot would steer now, and how it came about
    /// (whichever expert drives).
    pub fn autopilot_steer(&self) -> AutopilotSteer {
        self.autopilot
            .steer(&self.world, &self.car, self.s, &self.cfg.vehicle)
    }

    /// Speed the built-in speed controller aims for: cruise speed, lower
    /// ahead of curves so lateral acceleration stays bounded.
    fn target_speed(&self) -> f64 {
        let v = &self.cfg.vehicle;
        let max_kappa = (0..=5)
            .map(|k| self.world.track.curvature_at(self.s + k as f64 * 4.0).abs())
            .fold(0.0, f64::max);
        if max_kappa == 0.0 {
            v.cruise_speed
        } else {
            v.cruise_speed.min((v.max_lateral_accel / max_kappa).sqrt())
        }
    }

    /// Lane status of the current pose.
    pub fn lane_status(&self) -> LaneStatus {
        let track = &self.world.track;
        let tc = &track.config;
        let local = track.locate([self.car.x, self.car.y], Some(self.s), 30.0);
        let (s, d) = local.map_or((self.s, f64::INFINITY), |l| (l.s, l.d));
        let (_, road_yaw) = track.pose_at(s);
        let mut heading = self.car.yaw - road_yaw;
        heading = (heading + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        let lateral = d - tc.right_lane_offset();
        let half_width = self.cfg.vehicle.width_m / 2.0;
        LaneStatus {
            s,
            lateral_offset_m: lateral,
            heading_error_deg: heading.to_degrees(),
            lane_departure: lateral.abs() > tc.lane_width / 2.0,
            curb_contact: d.abs() + half_width > tc.half_road(),
        }
    }

    /// Applies normalised `steer` for one step (the speed is automatic: it
    /// brakes for road users ahead).
    pub fn step(&mut self, steer: f64) -> StepReport {
        let track = &self.world.track;
        let obstacle_ahead =
            self.traffic
                .obstacle_ahead(track, self.footprint(), self.car.speed, self.s);
        let stopped_for_light =
            self.lights
                .must_stop(self.front_s(), self.car.speed, self.time_s());
        let target = if obstacle_ahead || stopped_for_light {
            0.0
        } else {
            self.target_speed()
        };
        let front_before = self.front_s();
        let pedals = self.car.step(&self.cfg.vehicle, steer, target);
        let car = self.footprint();
        self.traffic
            .step(&self.world.track, self.cfg.vehicle.dt_s, self.s, car);
        self.steps += 1;
        let lane = self.lane_status();
        if lane.lateral_offset_m.is_finite() {
            self.s = lane.s;
        }
        self.autopilot.update(&self.world, &self.car, self.s);
        if !(self.traffic.users.is_empty() && self.lights.lights.is_empty()) {
            self.redraw_dynamic();
        }
        let ran_red_light = self
            .lights
            .ran_red(front_before, self.front_s(), self.time_s());
        let end_of_road = self.s > self.world.track.length() - 20.0;
        StepReport {
            pedals,
            lane,
            end_of_road,
            obstacle_ahead,
            collision: self.traffic.collision(&self.world.track, self.footprint()),
            stopped_for_light,
            ran_red_light,
        }
    }
}

/// One recorded frame's driving data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Record {
    pub frame: u32,
    /// The expert's command: the training label.
    pub steer: f64,
    /// What the car executed (expert + injected noise).
    pub executed_steer: f64,
    pub noise_active: bool,
    pub throttle: f64,
    pub brake: f64,
    pub speed: f64,
    pub x: f64,
    pub y: f64,
    pub yaw_deg: f64,
    pub lane: LaneStatus,
    /// The autopilot's probe corrections at this pose (whichever expert
    /// drives): non-zero when a side probe is off the road or in the
    /// opposite lane.
    pub probe_correction: f64,
}

/// Drives `frames` steps with the expert (plus `noise`), calling `sink` with
/// each frame before the step that follows it. Stops early at the road's end.
pub fn record_expert<E>(
    sim: &mut Simulator,
    frames: u32,
    noise: &NoiseConfig,
    rng: &mut Rng,
    mut sink: impl FnMut(&Frame, &Record) -> Result<(), E>,
) -> Result<u32, E> {
    drive_expert(sim, frames, noise, rng, |sim, record| {
        sink(sim.observe(), record)
    })
}

/// The records [`record_expert`] would produce, without rendering a frame
/// (for label statistics).
pub fn expert_labels(
    sim: &mut Simulator,
    frames: u32,
    noise: &NoiseConfig,
    rng: &mut Rng,
) -> Vec<Record> {
    let mut records = Vec::new();
    drive_expert(sim, frames, noise, rng, |_, record| {
        records.push(*record);
        Ok::<(), ()>(())
    })
    .expect("the sink never fails");
    records
}

fn drive_expert<E>(
    sim: &mut Simulator,
    frames: u32,
    noise: &NoiseConfig,
    rng: &mut Rng,
    mut sink: impl FnMut(&mut Simulator, &Record) -> Result<(), E>,
) -> Result<u32, E> {
    let mut injector = NoiseInjector::new(noise.clone());
    let mut pedals = Pedals::default();
    for frame in 0..frames {
        let lane = sim.lane_status();
        let steer = sim.expert_steer();
        let noise_value = injector.next(rng, sim.car().speed, sim.config().vehicle.dt_s);
        let executed = (steer + noise_value).clamp(-1.0, 1.0);
        let car = *sim.car();
        let autopilot = sim.autopilot_steer();
        let record = Record {
            frame,
            steer,
            executed_steer: executed,
            noise_active: noise_value != 0.0,
            throttle: pedals.throttle,
            brake: pedals.brake,
            speed: car.speed,
            x: car.x,
            y: car.y,
            yaw_deg: car.yaw.to_degrees(),
            lane,
            probe_correction: autopilot.probe_correction,
        };
        sink(sim, &record)?;
        let report = sim.step(executed);
        pedals = report.pedals;
        if report.end_of_road {
            return Ok(frame + 1);
        }
    }
    Ok(frames)
}

/// The world of `world_seed`: its road (at least `track_length_m` long; in a
/// town, the route through it) and its scenery.
pub fn build_world(cfg: &SimConfig, world_seed: u64, track_length_m: f64) -> World {
    let mut rng = Rng::new(world_seed);
    match cfg.world {
        WorldKind::Staircase => {
            let track = Track::generate(&cfg.track, track_length_m, &mut rng);
            World::generate(track, &mut rng)
        }
        WorldKind::Town => {
            let (town, route) = town_and_route(cfg, &mut rng, track_length_m);
            World::generate_town(town, route, &mut rng)
        }
    }
}

fn town_and_route(cfg: &SimConfig, rng: &mut Rng, track_length_m: f64) -> (Town, Route) {
    let town = Town::generate(&cfg.track, &cfg.town, rng);
    let route = town.route(track_length_m, rng);
    (town, route)
}

/// The road the car drives in the world of `world_seed`, without its
/// scenery (cheap): the staircase, or the route through the town.
pub fn road_of(cfg: &SimConfig, world_seed: u64, track_length_m: f64) -> Track {
    route_of(cfg, world_seed, track_length_m).track
}

/// [`road_of`] with the junctions along it (none on the staircase).
pub fn route_of(cfg: &SimConfig, world_seed: u64, track_length_m: f64) -> Route {
    let mut rng = Rng::new(world_seed);
    match cfg.world {
        WorldKind::Staircase => Route {
            track: Track::generate(&cfg.track, track_length_m, &mut rng),
            junctions: Vec::new(),
        },
        WorldKind::Town => town_and_route(cfg, &mut rng, track_length_m).1,
    }
}

/// The town of `world_seed` (None on the staircase) and the route through
/// it, without scenery: what a map of a drive shows.
pub fn town_of(cfg: &SimConfig, world_seed: u64, track_length_m: f64) -> (Option<Town>, Route) {
    match cfg.world {
        WorldKind::Staircase => (None, route_of(cfg, world_seed, track_length_m)),
        WorldKind::Town => {
            let (town, route) = town_and_route(cfg, &mut Rng::new(world_seed), track_length_m);
            (Some(town), route)
        }
    }
}

/// Arc lengths of the turns of a world's road (curves and, in a town,
/// turns at junctions), for placing test-episode starts.
pub fn turn_starts(cfg: &SimConfig, world_seed: u64, track_length_m: f64) -> Vec<(f64, Turn)> {
    road_of(cfg, world_seed, track_length_m).turns()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::Search;

    /// The renderer's pruned searches (segments near a run of pixels,
    /// solids behind the nearest hit skipped) render exactly what searching
    /// every segment and solid renders: in both worlds, on straights,
    /// curves and through junctions, among road users, dry and wet.
    #[test]
    fn the_renderers_pruned_searches_change_no_pixel() {
        let town = SimConfig {
            world: WorldKind::Town,
            traffic: TrafficConfig::shipped_town(),
            ..SimConfig::default()
        };
        for cfg in [SimConfig::default(), town] {
            let mut exhaustive = Renderer::new(cfg.camera);
            let mut frame = Frame::new(cfg.camera.width, cfg.camera.height);
            let mut compared = 0;
            for (seed, weather) in [(3, Weather::ClearNoon), (11, Weather::HardRainSunset)] {
                let mut sim = Simulator::new(cfg.clone(), weather, scenario(seed, 500.0));
                for step in 0..400 {
                    if step % 4 == 0 {
                        let pose = ViewPose {
                            x: sim.car.x,
                            y: sim.car.y,
                            yaw: sim.car.yaw,
                            track_s: sim.s,
                        };
                        let seed = 17 + step;
                        exhaustive.render_searching(
                            &sim.world,
                            pose,
                            &sim.atmosphere,
                            seed,
                            &mut frame,
                            Search::Exhaustive,
                        );
                        sim.renderer.render(
                            &sim.world,
                            pose,
                            &sim.atmosphere,
                            seed,
                            &mut sim.frame,
                        );
                        assert!(sim.frame == frame, "{:?} step {step}", cfg.world);
                        compared += 1;
                    }
                    let steer = sim.expert_steer();
                    if sim.step(steer).end_of_road {
                        break;
                    }
                }
            }
            assert!(compared > 150, "{:?}: {compared} frames", cfg.world);
        }
    }

    fn scenario(seed: u64, length: f64) -> Scenario {
        Scenario {
            world_seed: seed,
            track_length_m: length,
            start_s: 5.0,
            start_offset_m: 0.0,
            start_speed: 5.0,
        }
    }

    #[test]
    fn expert_completes_every_curve_of_a_long_track_in_its_lane() {
        let mut sim = Simulator::new(
            SimConfig::default(),
            Weather::ClearNoon,
            scenario(21, 3000.0),
        );
        let turns = sim.track().turns();
        assert!(turns.len() >= 20, "{} turns", turns.len());
        let mut max_offset: f64 = 0.0;
        let mut right_steer = Vec::new();
        let mut left_steer = Vec::new();
        loop {
            let steer = sim.expert_steer();
            assert!((-1.0..=1.0).contains(&steer));
            let s = sim.lane_status().s;
            match sim.track().segments[sim.track().segment_index_at(s)].turn() {
                Some(Turn::Right) => right_steer.push(steer),
                Some(Turn::Left) => left_steer.push(steer),
                None => {}
            }
            let report = sim.step(steer);
            assert!(
                !report.lane.lane_departure,
                "left its lane at s {:.1}: {:?}",
                report.lane.s, report.lane
            );
            assert!(
                !report.lane.curb_contact,
                "touched the curb at s {:.1}: {:?}",
                report.lane.s, report.lane
            );
            max_offset = max_offset.max(report.lane.lateral_offset_m.abs());
            if report.end_of_road {
                break;
            }
        }
        assert!(sim.lane_status().s > 2900.0);
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        assert!(
            mean(&right_steer) > 0.05,
            "right turns steer positive: {}",
            mean(&right_steer)
        );
        assert!(
            mean(&left_steer) < -0.05,
            "left turns steer negative: {}",
            mean(&left_steer)
        );
        assert!(max_offset < 1.0, "max offset {max_offset}");
    }

    #[test]
    fn noise_pushes_the_car_off_centre_and_the_expert_recovers() {
        let mut sim = Simulator::new(SimConfig::default(), Weather::ClearNoon, scenario(4, 800.0));
        let noise = NoiseConfig {
            start_probability: 0.1,
            ..NoiseConfig::default()
        };
        let mut rng = Rng::new(1);
        let mut records = Vec::new();
        record_expert(&mut sim, 600, &noise, &mut rng, |_, r| {
            records.push(*r);
            Ok::<(), ()>(())
        })
        .unwrap();
        assert!(records.iter().filter(|r| r.noise_active).count() > 50);
        let max_offset = records
            .iter()
            .map(|r| r.lane.lateral_offset_m.abs())
            .fold(0.0, f64::max);
        assert!(max_offset > 0.3, "noise moves the car: {max_offset}");
        assert!(records.iter().all(|r| !r.lane.lane_departure));
        // While off centre the label steers back: against the offset.
        let corrective = records
            .iter()
            .filter(|r| {
                r.lane.lateral_offset_m.abs() > 0.25 && r.lane.heading_error_deg.abs() < 2.0
            })
            .filter(|r| sim.track().curvature_at(r.lane.s) == 0.0);
        for r in corrective {
            assert!(r.steer * r.lane.lateral_offset_m < 0.0, "{r:?}");
        }
    }

    #[test]
    fn pure_pursuit_drives_a_town_route_through_its_junctions_in_lane() {
        let cfg = SimConfig {
            world: WorldKind::Town,
            ..SimConfig::default()
        };
        cfg.validate().unwrap();
        for seed in [3, 8] {
            let mut sim = Simulator::new(cfg.clone(), Weather::ClearNoon, scenario(seed, 1500.0));
            let junctions = sim.world().junctions.clone();
            assert!(junctions.len() >= 5, "{}", junctions.len());
            loop {
                let report = sim.step(sim.expert_steer());
                assert!(
                    !report.lane.lane_departure && !report.lane.curb_contact,
                    "seed {seed}: at s {:.1}: {:?}",
                    report.lane.s,
                    report.lane
                );
                if report.end_of_road {
                    break;
                }
            }
            let last = junctions.last().expect("junctions");
            assert!(sim.lane_status().s > last.s_exit);
        }
    }

    /// CARLA's autopilot keeps its lane through curves and junctions (its
    /// probes hold it within about 0.3 m of the lane centre), and steers
    /// like CARLA's: with discrete probe corrections.
    #[test]
    fn autopilot_drives_town_routes_and_the_staircase_in_lane() {
        for (world, seed) in [
            (WorldKind::Town, 3),
            (WorldKind::Town, 8),
            (WorldKind::Town, 15),
            (WorldKind::Staircase, 21),
        ] {
            let mut cfg = SimConfig {
                world,
                ..SimConfig::default()
            };
            cfg.expert.kind = ExpertKind::Autopilot;
            let mut sim = Simulator::new(cfg, Weather::ClearNoon, scenario(seed, 1500.0));
            let (mut steps, mut corrected, mut fixed) = (0, 0, 0);
            let mut max_offset: f64 = 0.0;
            loop {
                let how = sim.autopilot_steer();
                assert!((-1.0..=1.0).contains(&how.steer));
                corrected += (how.probe_correction != 0.0) as u32;
                fixed += how.fixed_route as u32;
                let report = sim.step(sim.expert_steer());
                steps += 1;
                assert!(
                    !report.lane.lane_departure && !report.lane.curb_contact,
                    "{world:?} seed {seed}: at s {:.1} after {steps} steps: {:?}",
                    report.lane.s,
                    report.lane
                );
                max_offset = max_offset.max(report.lane.lateral_offset_m.abs());
                if report.end_of_road {
                    break;
                }
            }
            assert!(sim.lane_status().s > 1400.0);
            eprintln!("{world:?} seed {seed}: {corrected} of {steps} steps probe-corrected, {fixed} on a fixed route, max offset {max_offset:.2} m");
            assert!(
                corrected > 10,
                "{world:?}: {corrected} of {steps} corrected"
            );
            if world == WorldKind::Town {
                assert!(fixed > steps / 20, "{fixed} of {steps} on a fixed route");
            }
            assert!(
                max_offset < 1.2,
                "{world:?} seed {seed}: max offset {max_offset}"
            );
        }
    }
}
