//! Closed-loop driving: a policy steers the simulator car from a test
//! episode's recorded start, along its route, and is scored the way the
//! paper's videos are judged, but measurably.
//!
//! On the staircase a drive is through the episode's turn; in a town it
//! goes through the route's next `junctions` junctions (each exit drawn at
//! random when the data were recorded, as CARLA's autopilot picks them).
//! A drive succeeds when the car gets `exit_margin_m` past the end of the
//! last of them within the step budget without its centre ever leaving its
//! lane, without a side of the car ever touching a curb and without a
//! collision. The model is never told the route. With `route = "free"`
//! (the default) any legal exit is accepted: the route continues from the
//! street the car took ([`Simulator::reroute`]), as a CARLA car without a
//! command drives, and the exits that differ from the expert's pre-drawn
//! ones are counted. With `route = "expert"` a car that leaves a junction by
//! another legal exit counts a **wrong exit** (not a crash) and the drive
//! ends there. An illegal exit (back the way it came, over a closed side)
//! fails in both. The model only steers; speed
//! and braking (for road users and red lights) are the simulator's
//! longitudinal controller, as in the paper.

use fusion_sim::town::{RerouteLength, Route, RouteJunction};
use fusion_sim::track::{Track, Turn};
use fusion_sim::traffic::UserKind;
use fusion_sim::{Frame, SimConfig, Simulator, Weather};
use serde::{Deserialize, Serialize};

use crate::data::EpisodeScenario;

pub use crate::config::eval::{DriveConfig, RouteMode};

/// One closed-loop drive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriveResult {
    pub turn: Option<Turn>,
    /// Which exits the drive accepted (`closed_loop.drive.route`).
    #[serde(default = "route_of_old_reports")]
    pub route: RouteMode,
    /// To the goal, in lane, never on a curb, no collision.
    pub success: bool,
    /// Reached the goal (in lane or not).
    pub completed: bool,
    /// `route = "expert"`: left a junction by a legal exit other than the
    /// route's (the drive ended there; not counted as a lane departure or a
    /// crash). Never set with `route = "free"`.
    #[serde(default)]
    pub wrong_exit: bool,
    /// Junctions of the route the drive had to go through, and those it
    /// left by an exit the mode accepts (expert: the route's; free: any
    /// legal one).
    #[serde(default)]
    pub junctions: u32,
    #[serde(default)]
    pub junctions_passed: u32,
    /// Junctions left by a legal exit other than the one the expert drew
    /// for the route (at most 1 with `route = "expert"`, where it ends the drive).
    #[serde(default)]
    pub off_plan_exits: u32,
    /// The drive succeeded and took every exit the expert drew: what
    /// `route = "expert"` counts as a success (the same drive up to its
    /// first other exit, where that mode stops).
    #[serde(default)]
    pub success_on_plan: bool,
    /// Number of times the car's centre left its lane (entries into departure).
    pub lane_departures: u32,
    /// Number of times a side of the car went over a curb.
    pub curb_contacts: u32,
    /// Collisions (entries into contact) with vehicles and with pedestrians.
    #[serde(default)]
    pub vehicle_collisions: u32,
    #[serde(default)]
    pub pedestrian_collisions: u32,
    /// Times the car's front crossed a stop line on red.
    #[serde(default)]
    pub red_light_violations: u32,
    /// Mean |offset from the lane centre| over the drive, metres.
    pub mean_abs_lateral_m: f64,
    pub max_abs_lateral_m: f64,
    pub steps: u32,
    /// Car centre per step, world metres.
    #[serde(skip)]
    pub trajectory: Vec<[f64; 2]>,
    /// The route as driven, when the car left a junction by another legal
    /// exit with `route = "free"` (for the trajectory plots).
    #[serde(skip)]
    pub route_taken: Option<Route>,
}

/// The side of an axis-aligned junction square (half size `half`, in the
/// town's +x, +y, -x, -y order) that `p` lies beyond, if it lies outside.
fn side_outside(centre: [f64; 2], half: f64, p: [f64; 2]) -> Option<usize> {
    let (dx, dy) = (p[0] - centre[0], p[1] - centre[1]);
    if dx.abs().max(dy.abs()) <= half {
        return None;
    }
    Some(match (dx.abs() >= dy.abs(), dx >= 0.0, dy >= 0.0) {
        (true, true, _) => 0,
        (false, _, true) => 1,
        (true, false, _) => 2,
        (false, _, false) => 3,
    })
}

const SIDES: [[f64; 2]; 4] = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]];

/// How the car left a junction of its route.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Leaving {
    /// By the route's exit.
    Route,
    /// By a street the route did not take (not back the way it came),
    /// heading this way (in [`SIDES`] order).
    WrongExit(usize),
    /// Back out of its entry or over a closed side (onto the curb).
    Elsewhere,
}

/// Tracks the car through the junctions of its route.
struct JunctionWatch {
    junctions: Vec<RouteJunction>,
    half: f64,
    /// Index of the next junction the car must go through.
    next: usize,
    inside: bool,
    /// Lane departures and curb contacts (against the route) while inside:
    /// counted when the car leaves by the route's exit, dropped on a wrong
    /// exit (the route's lane is not the road the car took).
    held_departures: u32,
    held_curbs: u32,
    /// A corner of the car was off the town's carriageway while inside: a
    /// curb contact whichever way it leaves.
    touched_curb: bool,
    /// The car's centre at each step while inside (to measure its lane
    /// against the street it took, when the route changes there).
    inside_path: Vec<[f64; 2]>,
}

/// How far before a junction's mouth its zone starts, metres: where CARLA's
/// route planner hands the controller the junction's exit (the autopilot's
/// trigger position, docs/simulator.md). A model that starts a turn there
/// is taking an exit, not yet leaving its lane.
const ZONE_MARGIN_M: f64 = 5.0;

impl JunctionWatch {
    /// A watch over `junctions` (squares of half size `half`), before the first.
    fn new(junctions: Vec<RouteJunction>, half: f64) -> JunctionWatch {
        JunctionWatch {
            junctions,
            half,
            next: 0,
            inside: false,
            held_departures: 0,
            held_curbs: 0,
            touched_curb: false,
            inside_path: Vec::new(),
        }
    }

    /// Half size of the square around a junction within which the car is
    /// taking one of its exits.
    fn zone(&self) -> f64 {
        self.half + ZONE_MARGIN_M
    }

    fn side_of(&self, track: &Track, j: &RouteJunction, s: f64) -> Option<usize> {
        // A point on the route just outside the square, at arc length s.
        let (p, _) = track.point_at(s, 0.0);
        side_outside(j.centre, self.half - 0.5, p)
    }

    /// Lane departures (entries into departure) of the car centre along
    /// `path` against `track`'s right lane, from arc length `hint_s` on.
    fn departures_along(track: &Track, path: &[[f64; 2]], hint_s: f64) -> u32 {
        let tc = &track.config;
        let (mut s, mut was_out, mut n) = (hint_s, false, 0);
        for &p in path {
            let out = match track.locate(p, Some(s), 30.0) {
                Some(l) => {
                    s = l.s;
                    (l.d - tc.right_lane_offset()).abs() > tc.lane_width / 2.0
                }
                None => true,
            };
            n += (out && !was_out) as u32;
            was_out = out;
        }
        n
    }

    /// How the car at `p` leaves junction `j`, given the town's streets.
    fn leaving(&self, sim: &Simulator, j: &RouteJunction, p: [f64; 2]) -> Leaving {
        let track = sim.track();
        let Some(side) = side_outside(j.centre, self.zone(), p) else {
            return Leaving::Elsewhere;
        };
        let exit = self.side_of(track, j, j.s_exit + 1.0);
        let entry = self.side_of(track, j, j.s_entry - 1.0);
        if Some(side) == exit {
            return Leaving::Route;
        }
        let street_there = sim.world().town.as_ref().is_some_and(|town| {
            let d = SIDES[side];
            let probe = [
                j.centre[0] + d[0] * (self.zone() + 3.0),
                j.centre[1] + d[1] * (self.zone() + 3.0),
            ];
            town.on_road(probe)
        });
        if Some(side) != entry && street_there {
            Leaving::WrongExit(side)
        } else {
            Leaving::Elsewhere
        }
    }
}

/// The car's footprint corners are all on the town's carriageway.
fn on_town_road(sim: &Simulator) -> bool {
    let Some(town) = sim.world().town.as_ref() else {
        return true;
    };
    let f = sim.footprint();
    let (sy, cy) = f.yaw.sin_cos();
    [[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]]
        .iter()
        .all(|[a, b]| {
            let (u, v) = (a * f.half[0], b * f.half[1]);
            town.on_road([f.centre[0] + u * cy - v * sy, f.centre[1] + u * sy + v * cy])
        })
}

/// Drives `policy` (frame -> normalised steer) from `scenario`'s start in `weather`.
pub fn drive(
    sim_cfg: &SimConfig,
    weather: Weather,
    scenario: &EpisodeScenario,
    cfg: &DriveConfig,
    policy: impl FnMut(&Frame) -> f64,
) -> DriveResult {
    drive_seeing(sim_cfg, weather, scenario, cfg, true, policy)
}

/// [`drive`], the frames' RGB shaded only when `colour` (a policy whose RGB
/// camera failed reads only their depth: `Simulator::set_colour`).
pub fn drive_seeing(
    sim_cfg: &SimConfig,
    weather: Weather,
    scenario: &EpisodeScenario,
    cfg: &DriveConfig,
    colour: bool,
    mut policy: impl FnMut(&Frame) -> f64,
) -> DriveResult {
    let mut sim = Simulator::new(sim_cfg.clone(), weather, scenario.start);
    sim.set_colour(colour);
    let start_s = scenario.start.start_s;
    let ahead: Vec<RouteJunction> = sim
        .world()
        .junctions
        .iter()
        .filter(|j| j.s_entry >= start_s)
        .take(cfg.junctions as usize)
        .copied()
        .collect();
    let turn_end = scenario.turn_start_s.map(|turn_s| {
        let track = sim.track();
        track.segments[track.segment_index_at(turn_s + 0.1)].end_s()
    });
    let last_junction = ahead.last().map(|j| j.s_exit);
    let goal_s = match (turn_end, last_junction) {
        (None, None) => {
            start_s + cfg.max_steps as f64 * sim_cfg.vehicle.cruise_speed * sim_cfg.vehicle.dt_s
        }
        (a, b) => {
            let end = a.unwrap_or(0.0).max(b.unwrap_or(0.0)) + cfg.exit_margin_m;
            end.min(sim.track().length() - 1.0)
        }
    };
    let mut result = DriveResult {
        turn: scenario.turn,
        route: cfg.route,
        success: false,
        completed: false,
        wrong_exit: false,
        junctions: ahead.len() as u32,
        junctions_passed: 0,
        off_plan_exits: 0,
        success_on_plan: false,
        lane_departures: 0,
        curb_contacts: 0,
        vehicle_collisions: 0,
        pedestrian_collisions: 0,
        red_light_violations: 0,
        mean_abs_lateral_m: 0.0,
        max_abs_lateral_m: 0.0,
        steps: 0,
        trajectory: Vec::new(),
        route_taken: None,
    };
    let mut watch = JunctionWatch::new(ahead, sim_cfg.town.junction_half_size(&sim_cfg.track));
    let mut goal_s = goal_s;
    let (mut was_departed, mut was_on_curb) = (false, false);
    let mut was_touching = None;
    let mut lateral_sum = 0.0;
    for _ in 0..cfg.max_steps {
        let steer = policy(sim.observe());
        let report = sim.step(if steer.is_finite() { steer } else { 0.0 });
        let mut lane = report.lane;
        let p = [sim.car().x, sim.car().y];
        result.steps += 1;
        result.trajectory.push(p);
        let junction = watch.junctions.get(watch.next).copied();
        let in_square = junction.is_some_and(|j| side_outside(j.centre, watch.zone(), p).is_none());
        let mut leaving = None;
        match (watch.inside, in_square, junction) {
            (false, true, _) => watch.inside = true,
            (true, false, Some(j)) => leaving = Some(watch.leaving(&sim, &j, p)),
            _ => {}
        }
        let (departures, curbs) = if watch.inside {
            (&mut watch.held_departures, &mut watch.held_curbs)
        } else {
            (&mut result.lane_departures, &mut result.curb_contacts)
        };
        if lane.lane_departure && !was_departed {
            *departures += 1;
        }
        if lane.curb_contact && !was_on_curb {
            *curbs += 1;
        }
        if watch.inside {
            watch.touched_curb |= !on_town_road(&sim);
            watch.inside_path.push(p);
        }
        (was_departed, was_on_curb) = (lane.lane_departure, lane.curb_contact);
        if let (Some(how), Some(j)) = (leaving, junction) {
            match how {
                Leaving::WrongExit(side) => {
                    result.off_plan_exits += 1;
                    // The route's lane is not the road the car took: only
                    // the town's curbs count inside the junction.
                    result.curb_contacts += watch.touched_curb as u32;
                    let rerouted = cfg.route == RouteMode::Free
                        && take_the_exit(&mut sim, &mut watch, &j, side, cfg, &mut goal_s);
                    if rerouted {
                        // From here on the lane is the street taken's.
                        lane = sim.lane_status();
                        (was_departed, was_on_curb) = (lane.lane_departure, lane.curb_contact);
                        result.junctions_passed += 1;
                        result.lane_departures += watch.held_departures;
                        result.route_taken = Some(Route {
                            track: sim.track().clone(),
                            junctions: sim.world().junctions.clone(),
                        });
                    } else {
                        result.wrong_exit = true;
                    }
                }
                _ => {
                    result.lane_departures += watch.held_departures;
                    result.curb_contacts += watch.held_curbs;
                    result.junctions_passed += (how == Leaving::Route) as u32;
                }
            }
            watch.inside = false;
            watch.next += 1;
            (watch.held_departures, watch.held_curbs, watch.touched_curb) = (0, 0, false);
            watch.inside_path.clear();
        }
        if report.collision.is_some() && report.collision != was_touching {
            match report.collision {
                Some(UserKind::Vehicle) => result.vehicle_collisions += 1,
                Some(UserKind::Pedestrian) => result.pedestrian_collisions += 1,
                None => {}
            }
        }
        was_touching = report.collision;
        result.red_light_violations += report.ran_red_light as u32;
        let offset = if lane.lateral_offset_m.is_finite() {
            lane.lateral_offset_m.abs().min(10.0)
        } else {
            10.0
        };
        lateral_sum += offset;
        result.max_abs_lateral_m = result.max_abs_lateral_m.max(offset);
        if result.wrong_exit {
            break;
        }
        if lane.s >= goal_s && !watch.inside {
            result.completed = true;
            break;
        }
        // Far off the road (a junction square bounds the car itself): over.
        if (offset > 8.0 && !watch.inside) || report.end_of_road {
            break;
        }
    }
    // A drive that ends inside a junction's zone (out of steps, off the
    // road) took no other exit: what it did there counts.
    if watch.inside && !result.wrong_exit {
        result.lane_departures += watch.held_departures;
        result.curb_contacts += watch.held_curbs;
    }
    result.mean_abs_lateral_m = lateral_sum / result.steps.max(1) as f64;
    result.success = result.completed
        && result.lane_departures == 0
        && result.curb_contacts == 0
        && result.vehicle_collisions + result.pedestrian_collisions == 0;
    result.success_on_plan = result.success && result.off_plan_exits == 0;
    result
}

/// `route = "free"`: the car left junction `j` heading `side`, a legal exit
/// other than the route's. Continues the route from that street
/// ([`Simulator::reroute`]) through the junctions the drive still has to
/// pass, moves the goal past the last of them and re-measures the lane
/// departures inside the junction against the street taken (into
/// `watch.held_departures`). False when the simulator cannot re-route.
fn take_the_exit(
    sim: &mut Simulator,
    watch: &mut JunctionWatch,
    j: &RouteJunction,
    side: usize,
    cfg: &DriveConfig,
    goal_s: &mut f64,
) -> bool {
    let Some(index) = sim
        .world()
        .junctions
        .iter()
        .position(|x| x.s_entry == j.s_entry)
    else {
        return false;
    };
    let remaining = watch.junctions.len() - watch.next - 1;
    if !sim.reroute(index, side, reroute_length(cfg, remaining)) {
        return false;
    }
    // This junction, then the new route's next `remaining`; the caller's
    // `next += 1` moves onto the first of those.
    let world = sim.world();
    watch.junctions = world.junctions[index..]
        .iter()
        .take(remaining + 1)
        .copied()
        .collect();
    watch.next = 0;
    let last_exit = watch.junctions.last().map_or(j.s_exit, |x| x.s_exit);
    *goal_s = (last_exit + cfg.exit_margin_m).min(sim.track().length() - 1.0);
    watch.held_departures =
        JunctionWatch::departures_along(sim.track(), &watch.inside_path, j.s_entry);
    true
}

/// How far a re-routed drive's new route must go: through the
/// `junctions_after` junctions it still has to pass, and past the goal.
fn reroute_length(cfg: &DriveConfig, junctions_after: usize) -> RerouteLength {
    RerouteLength {
        min_length: 0.0,
        junctions_after,
        tail_m: cfg.exit_margin_m + ROUTE_TAIL_M,
    }
}

/// Road a re-routed drive keeps past the exit margin of its last junction,
/// metres: the simulator reports the end of the road 20 m before it
/// (`StepReport::end_of_road`), plus 5 m to spare (a design choice).
const ROUTE_TAIL_M: f64 = 25.0;

/// Reports written before `closed_loop.drive.route` existed drove the
/// expert's route.
fn route_of_old_reports() -> RouteMode {
    RouteMode::Expert
}

/// Summary over many drives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriveSummary {
    /// Which exits the drives accepted (that of the first drive).
    #[serde(default = "route_of_old_reports")]
    pub route: RouteMode,
    pub drives: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// Successes that also took every exit the expert drew (equal to
    /// `successes` with `route = "expert"`).
    #[serde(default)]
    pub successes_on_plan: usize,
    /// Junctions left by a legal exit other than the expert's.
    #[serde(default)]
    pub off_plan_exits: u32,
    /// Drives that got through the turn at all (possibly out of lane or over a curb).
    pub completions: usize,
    /// Drives that ended at a wrong (legal) exit.
    #[serde(default)]
    pub wrong_exits: usize,
    /// Junctions the drives had to go through, and went through by the route's exit.
    #[serde(default)]
    pub junctions: u32,
    #[serde(default)]
    pub junctions_passed: u32,
    pub lane_departures: u32,
    pub curb_contacts: u32,
    #[serde(default)]
    pub vehicle_collisions: u32,
    #[serde(default)]
    pub pedestrian_collisions: u32,
    #[serde(default)]
    pub red_light_violations: u32,
    pub mean_abs_lateral_m: f64,
}

pub fn summarise(results: &[DriveResult]) -> DriveSummary {
    let n = results.len();
    let successes = results.iter().filter(|r| r.success).count();
    DriveSummary {
        route: results.first().map_or(RouteMode::default(), |r| r.route),
        drives: n,
        successes,
        successes_on_plan: results.iter().filter(|r| r.success_on_plan).count(),
        off_plan_exits: results.iter().map(|r| r.off_plan_exits).sum(),
        success_rate: if n == 0 {
            0.0
        } else {
            successes as f64 / n as f64
        },
        completions: results.iter().filter(|r| r.completed).count(),
        wrong_exits: results.iter().filter(|r| r.wrong_exit).count(),
        junctions: results.iter().map(|r| r.junctions).sum(),
        junctions_passed: results.iter().map(|r| r.junctions_passed).sum(),
        lane_departures: results.iter().map(|r| r.lane_departures).sum(),
        curb_contacts: results.iter().map(|r| r.curb_contacts).sum(),
        vehicle_collisions: results.iter().map(|r| r.vehicle_collisions).sum(),
        pedestrian_collisions: results.iter().map(|r| r.pedestrian_collisions).sum(),
        red_light_violations: results.iter().map(|r| r.red_light_violations).sum(),
        mean_abs_lateral_m: if n == 0 {
            0.0
        } else {
            results.iter().map(|r| r.mean_abs_lateral_m).sum::<f64>() / n as f64
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fusion_sim::Scenario;

    fn turn_scenario(want: Turn) -> EpisodeScenario {
        turn_scenario_in(&SimConfig::default(), want)
    }

    fn turn_scenario_in(cfg: &SimConfig, want: Turn) -> EpisodeScenario {
        for seed in 0.. {
            let turns = fusion_sim::sim::turn_starts(cfg, seed, 600.0);
            if let Some(&(s, t)) = turns.iter().find(|(s, t)| *t == want && *s > 40.0) {
                let start = Scenario {
                    world_seed: seed,
                    track_length_m: 600.0,
                    start_s: s - 30.0,
                    start_offset_m: 0.0,
                    start_speed: 7.0,
                };
                return EpisodeScenario {
                    start,
                    turn: Some(t),
                    turn_start_s: Some(s),
                };
            }
        }
        unreachable!()
    }

    #[test]
    fn the_expert_succeeds_and_a_straight_wheel_fails_the_turn() {
        let cfg = SimConfig::default();
        for want in [Turn::Left, Turn::Right] {
            let scenario = turn_scenario(want);
            // The expert as a policy (it reads the state, not the frame).
            let mut sim = Simulator::new(cfg.clone(), Weather::ClearNoon, scenario.start);
            let expert = drive(
                &cfg,
                Weather::ClearNoon,
                &scenario,
                &DriveConfig::default(),
                |_| {
                    let s = sim.expert_steer();
                    sim.step(s);
                    s
                },
            );
            assert!(expert.success, "{want:?}: {expert:?}");
            assert!(expert.mean_abs_lateral_m < 0.3);
            let straight = drive(
                &cfg,
                Weather::ClearNoon,
                &scenario,
                &DriveConfig::default(),
                |_| 0.0,
            );
            assert!(
                !straight.success,
                "{want:?}: driving straight must not pass a turn"
            );
            assert!(straight.lane_departures + straight.curb_contacts > 0);
        }
    }

    fn town(traffic: fusion_sim::traffic::TrafficConfig) -> SimConfig {
        let mut cfg = SimConfig {
            world: fusion_sim::WorldKind::Town,
            traffic,
            ..SimConfig::default()
        };
        cfg.expert.kind = fusion_sim::expert::ExpertKind::Autopilot;
        cfg.validate().unwrap();
        cfg
    }

    /// In the town with traffic and lights the autopilot gets through its
    /// turns (junctions included) with no collision and no red light run.
    #[test]
    fn the_autopilot_succeeds_in_town_traffic() {
        let cfg = town(fusion_sim::traffic::TrafficConfig::shipped_town());
        let drive_cfg = DriveConfig {
            max_steps: 1500,
            ..DriveConfig::default()
        };
        for want in [Turn::Left, Turn::Right] {
            let scenario = turn_scenario_in(&cfg, want);
            let mut sim = Simulator::new(cfg.clone(), Weather::ClearNoon, scenario.start);
            let mut r = drive(&cfg, Weather::ClearNoon, &scenario, &drive_cfg, |_| {
                let s = sim.expert_steer();
                sim.step(s);
                s
            });
            r.trajectory.clear();
            assert!(r.success, "{want:?}: {r:?}");
            // Several junctions, each left by the route's exit.
            assert_eq!(r.junctions, 3, "{want:?}: {r:?}");
            assert_eq!(r.junctions_passed, 3, "{want:?}: {r:?}");
            assert!(!r.wrong_exit);
            assert_eq!(r.vehicle_collisions + r.pedestrian_collisions, 0);
            assert_eq!(r.red_light_violations, 0);
        }
    }

    /// The steer that points `car` at `target` (its heading error over the
    /// maximum steer angle, clamped).
    fn steer_at(cfg: &SimConfig, car: &fusion_sim::vehicle::VehicleState, target: [f64; 2]) -> f64 {
        let want = (target[1] - car.y).atan2(target[0] - car.x);
        let err = (want - car.yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        (err.to_degrees() / cfg.vehicle.max_steer_deg).clamp(-1.0, 1.0)
    }

    /// Runs `check` on the town drives of seeds `0..seeds` until `wanted`
    /// of them had a junction it could check (it returns false to skip a
    /// seed); fails when fewer did.
    fn check_seeds(wanted: usize, seeds: u64, what: &str, mut check: impl FnMut(u64) -> bool) {
        let mut checked = 0;
        for seed in 0..seeds {
            checked += check(seed) as usize;
            if checked == wanted {
                return;
            }
        }
        panic!("only {checked} {what}");
    }

    /// A drive of 600 m of route in town `seed`, from 20 m in, with no turn to pass.
    fn town_drive(seed: u64) -> EpisodeScenario {
        EpisodeScenario {
            start: Scenario {
                world_seed: seed,
                track_length_m: 600.0,
                start_s: 20.0,
                start_offset_m: 0.0,
                start_speed: 7.0,
            },
            turn: None,
            turn_start_s: None,
        }
    }

    /// With `route = "expert"`, a policy that follows the route but leaves its first junction by
    /// another street: a wrong exit, which ends the drive and is neither a
    /// lane departure nor a curb contact nor a success.
    #[test]
    fn a_legal_exit_other_than_the_routes_is_a_wrong_exit() {
        let cfg = town(fusion_sim::traffic::TrafficConfig::default());
        let half = cfg.town.junction_half_size(&cfg.track);
        check_seeds(
            3,
            40,
            "junctions with a street the route does not take",
            |seed| {
                let scenario = town_drive(seed);
                let mut sim = Simulator::new(cfg.clone(), Weather::ClearNoon, scenario.start);
                let Some(j) = sim
                    .world()
                    .junctions
                    .iter()
                    .find(|j| j.s_entry > 40.0)
                    .copied()
                else {
                    return false;
                };
                // A street of the junction that is neither the route's way in nor its way out.
                let watch = JunctionWatch::new(vec![j], half);
                let entry = watch.side_of(sim.track(), &j, j.s_entry - 1.0);
                let exit = watch.side_of(sim.track(), &j, j.s_exit + 1.0);
                let town = sim.world().town.clone().expect("a town");
                let Some(side) = (0..4).find(|&k| {
                    let d = SIDES[k];
                    Some(k) != entry
                        && Some(k) != exit
                        && town.on_road([
                            j.centre[0] + d[0] * (half + 8.0),
                            j.centre[1] + d[1] * (half + 8.0),
                        ])
                }) else {
                    return false;
                };
                // Aim for the right lane of that street, 15 m out, once near the junction.
                let d = SIDES[side];
                let target = [
                    j.centre[0] + d[0] * (half + 15.0) - d[1] * 1.75,
                    j.centre[1] + d[1] * (half + 15.0) + d[0] * 1.75,
                ];
                let mut r = drive(
                    &cfg,
                    Weather::ClearNoon,
                    &scenario,
                    &DriveConfig {
                        max_steps: 600,
                        route: RouteMode::Expert,
                        ..DriveConfig::default()
                    },
                    |_| {
                        let car = *sim.car();
                        let near = (car.x - j.centre[0]).hypot(car.y - j.centre[1]) < half + 4.0;
                        let s = if near {
                            steer_at(&cfg, &car, target)
                        } else {
                            sim.expert_steer()
                        };
                        sim.step(s);
                        s
                    },
                );
                r.trajectory.clear();
                assert!(r.wrong_exit, "seed {seed}: {r:?}");
                assert!(!r.completed && !r.success, "seed {seed}: {r:?}");
                assert_eq!(r.junctions_passed, 0, "seed {seed}: {r:?}");
                assert_eq!(r.lane_departures, 0, "seed {seed}: {r:?}");
                assert_eq!(summarise(&[r.clone(), r]).wrong_exits, 2);
                true
            },
        );
    }

    /// The first junction at least 40 m into `town_drive(seed)`, with its
    /// index, the drive's junctions after it, and the side (in `SIDES`
    /// order) straight on, when that is a legal exit the route does not
    /// take (the route turns there).
    fn junction_with_another_exit(
        cfg: &SimConfig,
        sim: &Simulator,
        drive_cfg: &DriveConfig,
    ) -> Option<(usize, RouteJunction, usize, usize)> {
        let half = cfg.town.junction_half_size(&cfg.track);
        let start_s = 20.0;
        let ahead: Vec<usize> = (0..sim.world().junctions.len())
            .filter(|&i| sim.world().junctions[i].s_entry >= start_s)
            .take(drive_cfg.junctions as usize)
            .collect();
        let index = *ahead.first()?;
        let j = sim.world().junctions[index];
        if j.s_entry < 40.0 {
            return None;
        }
        let watch = JunctionWatch::new(vec![j], half);
        let entry = watch.side_of(sim.track(), &j, j.s_entry - 1.0);
        let exit = watch.side_of(sim.track(), &j, j.s_exit + 1.0);
        let town = sim.world().town.as_ref()?;
        let side = (entry? + 2) % 4;
        let d = SIDES[side];
        let open = town.on_road([
            j.centre[0] + d[0] * (half + 8.0),
            j.centre[1] + d[1] * (half + 8.0),
        ]);
        (open && Some(side) != exit).then_some((index, j, side, ahead.len() - 1))
    }

    /// A car that goes straight on where the route turns (a legal exit the
    /// expert did not draw), holding its lane, then follows the street it
    /// took, succeeds with `route = "free"`, where the route continues from
    /// that street, and is a wrong exit with `route = "expert"`; both count
    /// the exit as off the expert's plan.
    #[test]
    fn another_legal_exit_succeeds_in_free_mode_and_is_a_wrong_exit_in_expert_mode() {
        let cfg = town(fusion_sim::traffic::TrafficConfig::default());
        let zone = cfg.town.junction_half_size(&cfg.track) + ZONE_MARGIN_M;
        check_seeds(
            3,
            60,
            "junctions where the route turns and straight on is open",
            |seed| {
                let scenario = town_drive(seed);
                let free = DriveConfig {
                    max_steps: 1500,
                    route: RouteMode::Free,
                    ..DriveConfig::default()
                };
                let probe = Simulator::new(cfg.clone(), Weather::ClearNoon, scenario.start);
                let Some((index, j, side, after)) = junction_with_another_exit(&cfg, &probe, &free)
                else {
                    return false;
                };
                let d = SIDES[side];
                // The right lane's centre of the street straight on, 15 m out.
                let target = [
                    j.centre[0] + d[0] * (zone + 10.0) - d[1] * 1.75,
                    j.centre[1] + d[1] * (zone + 10.0) + d[0] * 1.75,
                ];
                let mut results = Vec::new();
                for route in [RouteMode::Free, RouteMode::Expert] {
                    let drive_cfg = DriveConfig {
                        route,
                        ..free.clone()
                    };
                    // A twin of the drive's simulator: the autopilot up to the
                    // junction, straight on through it, then (re-routed as the
                    // free drive is, at the same step) the autopilot again.
                    let mut twin = Simulator::new(cfg.clone(), Weather::ClearNoon, scenario.start);
                    let mut phase = 0;
                    let mut r = drive(&cfg, Weather::ClearNoon, &scenario, &drive_cfg, |_| {
                        let car = *twin.car();
                        let inside = side_outside(j.centre, zone, [car.x, car.y]).is_none();
                        if phase == 0 && inside {
                            phase = 1;
                        }
                        if phase == 1 && !inside {
                            assert!(twin.reroute(index, side, reroute_length(&drive_cfg, after)));
                            phase = 2;
                        }
                        let s = if phase == 1 {
                            steer_at(&cfg, &car, target)
                        } else {
                            twin.expert_steer()
                        };
                        twin.step(s);
                        s
                    });
                    r.trajectory.clear();
                    results.push(r);
                }
                let (free_r, expert_r) = (&results[0], &results[1]);
                assert!(free_r.success, "seed {seed}: {free_r:?}");
                assert!(
                    !free_r.wrong_exit && !free_r.success_on_plan,
                    "seed {seed}: {free_r:?}"
                );
                assert_eq!(free_r.off_plan_exits, 1, "seed {seed}: {free_r:?}");
                assert_eq!(
                    free_r.junctions_passed, free_r.junctions,
                    "seed {seed}: {free_r:?}"
                );
                assert!(free_r.route_taken.is_some());
                assert!(
                    expert_r.wrong_exit && !expert_r.success,
                    "seed {seed}: {expert_r:?}"
                );
                assert_eq!(expert_r.off_plan_exits, 1, "seed {seed}: {expert_r:?}");
                assert_eq!(expert_r.junctions_passed, 0, "seed {seed}: {expert_r:?}");
                let summary = summarise(&results[..1]);
                assert_eq!((summary.successes, summary.successes_on_plan), (1, 0));
                assert_eq!(summary.route, RouteMode::Free);
                true
            },
        );
    }

    /// Driving straight on into a junction's closed side (over the curb,
    /// off the road) is no legal exit: it fails in both modes, with no
    /// re-route and no off-plan exit.
    #[test]
    fn an_illegal_exit_fails_in_both_modes() {
        let cfg = town(fusion_sim::traffic::TrafficConfig::default());
        let half = cfg.town.junction_half_size(&cfg.track);
        check_seeds(
            2,
            60,
            "junctions with a closed side straight ahead",
            |seed| {
                let scenario = town_drive(seed);
                let probe = Simulator::new(cfg.clone(), Weather::ClearNoon, scenario.start);
                let Some(j) = probe
                    .world()
                    .junctions
                    .iter()
                    .find(|j| j.s_entry >= 40.0)
                    .copied()
                else {
                    return false;
                };
                // The side straight ahead must be closed (a T-junction's stem).
                let (_, yaw) = probe.track().pose_at(j.s_entry);
                let ahead = [
                    j.centre[0] + yaw.cos() * (half + 8.0),
                    j.centre[1] + yaw.sin() * (half + 8.0),
                ];
                let town = probe.world().town.clone().expect("a town");
                if town.on_road(ahead) {
                    return false;
                }
                for route in [RouteMode::Free, RouteMode::Expert] {
                    let drive_cfg = DriveConfig {
                        max_steps: 600,
                        route,
                        ..DriveConfig::default()
                    };
                    let mut twin = Simulator::new(cfg.clone(), Weather::ClearNoon, scenario.start);
                    let mut r = drive(&cfg, Weather::ClearNoon, &scenario, &drive_cfg, |_| {
                        let car = *twin.car();
                        let near = (car.x - j.centre[0]).hypot(car.y - j.centre[1]) < half + 4.0;
                        let s = if near { 0.0 } else { twin.expert_steer() };
                        twin.step(s);
                        s
                    });
                    r.trajectory.clear();
                    assert!(!r.success && !r.completed, "seed {seed} {route:?}: {r:?}");
                    assert!(
                        !r.wrong_exit && r.route_taken.is_none(),
                        "seed {seed} {route:?}: {r:?}"
                    );
                    assert_eq!(r.off_plan_exits, 0, "seed {seed} {route:?}: {r:?}");
                    assert!(r.curb_contacts > 0, "seed {seed} {route:?}: {r:?}");
                }
                true
            },
        );
    }

    /// A car that circles inside a junction until its steps run out took no
    /// other exit: its lane departures there count.
    #[test]
    fn departures_inside_a_junction_count_when_the_drive_ends_there() {
        let cfg = town(fusion_sim::traffic::TrafficConfig::default());
        let half = cfg.town.junction_half_size(&cfg.track);
        let scenario = town_drive(3);
        let mut sim = Simulator::new(cfg.clone(), Weather::ClearNoon, scenario.start);
        let j = *sim
            .world()
            .junctions
            .iter()
            .find(|j| j.s_entry > 20.0)
            .expect("a junction");
        let mut circling = false;
        let r = drive(
            &cfg,
            Weather::ClearNoon,
            &scenario,
            &DriveConfig {
                max_steps: 400,
                ..DriveConfig::default()
            },
            |_| {
                let car = *sim.car();
                circling |= (car.x - j.centre[0]).abs().max((car.y - j.centre[1]).abs()) < half;
                // Full lock: a circle of about 1 m radius, inside the square.
                let s = if circling { 1.0 } else { sim.expert_steer() };
                sim.step(s);
                s
            },
        );
        assert!(circling);
        assert!(
            !r.wrong_exit && !r.completed && !r.success,
            "{:?}",
            (r.steps, r.junctions_passed)
        );
        assert!(
            r.lane_departures > 0,
            "{:?}",
            (r.lane_departures, r.curb_contacts)
        );
    }

    /// A policy that swerves onto a crowded sidewalk hits pedestrians; the
    /// collisions are counted and fail the drive.
    #[test]
    fn collisions_are_counted_and_fail_the_drive() {
        let cfg = town(fusion_sim::traffic::TrafficConfig {
            pedestrians_per_km: 400.0,
            ..fusion_sim::traffic::TrafficConfig::default()
        });
        let mut hits = 0;
        for want in [Turn::Left, Turn::Right] {
            let scenario = turn_scenario_in(&cfg, want);
            let r = drive(
                &cfg,
                Weather::ClearNoon,
                &scenario,
                &DriveConfig::default(),
                |_| 0.35,
            );
            if r.pedestrian_collisions > 0 {
                hits += r.pedestrian_collisions;
                assert!(!r.success);
            }
            let s = summarise(&[r.clone(), r.clone()]);
            assert_eq!(s.pedestrian_collisions, 2 * r.pedestrian_collisions);
        }
        assert!(hits > 0, "swerving onto the sidewalk hit nobody");
    }
}
