//! A Town01-like road network: a grid of blocks whose streets meet at
//! T-junctions and four-way junctions, with curved corners where a street
//! bends, and routes through it that pick their exit at every junction at
//! random among the legal ones (as CARLA 0.8's route planners do).
//!
//! Streets run along the grid axes (CARLA's convention: yaw 0 is +x, yaw
//! 90 degrees is +y). Every street is two lanes between raised sidewalks, as
//! in the staircase world (`track.rs`), and uses its [`TrackConfig`] for the
//! cross-section and the radius range of the curved corners.
//!
//! A junction is a square of half-size `c = lane_width + corner_radius_m`
//! around its node: streets end at its sides (their "mouths"), the curb turns
//! the corner on a circle of radius `corner_radius_m` wherever two streets
//! meet, and runs straight along a T-junction's closed side. A route through
//! a junction follows the road centreline on a straight or on a quarter
//! circle of radius `c` (its right lane at `c - lane_width / 2` for a right
//! turn, `c + lane_width / 2` for a left one).

use serde::{Deserialize, Serialize};

use crate::rng::Rng;
use crate::track::{Segment, Track, TrackConfig};

/// Shape of the grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TownConfig {
    /// Blocks along x and along y. CARLA's Town01 is about 4 x 3 blocks.
    pub blocks_x: u32,
    pub blocks_y: u32,
    /// Block side length range, centreline to centreline, metres
    /// (Town01's blocks: roughly 50-100 m).
    pub block_min_m: f64,
    pub block_max_m: f64,
    /// Curb radius at a junction's corners, metres (an urban street corner).
    pub corner_radius_m: f64,
    /// Chance that an interior street is left out, turning its two
    /// four-way junctions into T-junctions (Town01 is mostly T-junctions).
    pub removed_street_fraction: f64,
}

impl Default for TownConfig {
    fn default() -> Self {
        TownConfig {
            blocks_x: 4,
            blocks_y: 3,
            block_min_m: 55.0,
            block_max_m: 95.0,
            corner_radius_m: 6.0,
            removed_street_fraction: 0.4,
        }
    }
}

/// Shortest straight left between two mouths, metres.
const MIN_STREET_M: f64 = 10.0;

impl TownConfig {
    /// Half-size of a junction square.
    pub fn junction_half_size(&self, track: &TrackConfig) -> f64 {
        track.half_road() + self.corner_radius_m
    }

    /// Checks ranges against the street cross-section; returns the field and the problem.
    pub fn validate(&self, track: &TrackConfig) -> Result<(), String> {
        if self.blocks_x.max(self.blocks_y) < 2 || self.blocks_x.min(self.blocks_y) < 1 {
            return Err(format!(
                "blocks_x must be at least 2 (or blocks_y): a {} x {} grid of blocks has no junction",
                self.blocks_x, self.blocks_y
            ));
        }
        if self.blocks_x > 16 || self.blocks_y > 16 {
            return Err(format!(
                "blocks_x must be at most 16 (and blocks_y), got {} x {}",
                self.blocks_x, self.blocks_y
            ));
        }
        if !(self.corner_radius_m > 0.0 && self.corner_radius_m.is_finite()) {
            return Err(format!(
                "corner_radius_m must be positive, got {}",
                self.corner_radius_m
            ));
        }
        if !(0.0..1.0).contains(&self.removed_street_fraction) {
            return Err(format!(
                "removed_street_fraction must be in [0, 1), got {}",
                self.removed_street_fraction
            ));
        }
        let mouth = self.junction_half_size(track).max(track.radius_max);
        let need = 2.0 * mouth + MIN_STREET_M;
        if !(self.block_min_m >= need && self.block_min_m.is_finite()) {
            return Err(format!(
                "block_min_m must be at least {need:.1} m (two junctions or curves of this \
                 town plus a {MIN_STREET_M} m street), got {}",
                self.block_min_m
            ));
        }
        if !(self.block_max_m >= self.block_min_m && self.block_max_m.is_finite()) {
            return Err(format!(
                "block_max_m ({}) is below block_min_m ({})",
                self.block_max_m, self.block_min_m
            ));
        }
        Ok(())
    }
}

/// Grid directions, in yaw order: index `k` has yaw `k * 90` degrees.
const DIRS: [[i32; 2]; 4] = [[1, 0], [0, 1], [-1, 0], [0, -1]];

fn dir_yaw(k: usize) -> f64 {
    k as f64 * std::f64::consts::FRAC_PI_2
}

/// Which way a route leaves a junction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Exit {
    Left,
    Straight,
    Right,
}

/// A junction square (T or four-way) around a grid node.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Junction {
    pub centre: [f64; 2],
    /// Streets leaving the square, in [`DIRS`] order (+x, +y, -x, -y).
    pub arms: [bool; 4],
    /// Half-size of the square, metres.
    pub half_size: f64,
    /// Curb radius at the corners, metres.
    pub corner_radius: f64,
}

impl Junction {
    /// Distance-like lateral offset of `p` for the ground: `|d| <= half_road`
    /// on the carriageway, growing with the distance from it outside (so
    /// the sidewalk band and the curb faces follow the junction's curbs).
    /// None outside the square.
    pub fn ground_offset(&self, p: [f64; 2], half_road: f64) -> Option<f64> {
        junction_offset(
            [p[0] - self.centre[0], p[1] - self.centre[1]],
            self.arms,
            self.half_size,
            self.corner_radius,
            half_road,
        )
    }
}

/// [`Junction::ground_offset`] in the square's own frame (generic over the
/// float type, so the renderer can call it in f32).
pub fn junction_offset<F: Float>(
    q: [F; 2],
    arms: [bool; 4],
    half_size: F,
    corner_radius: F,
    half_road: F,
) -> Option<F> {
    let (ax, ay) = (q[0].abs(), q[1].abs());
    if ax > half_size || ay > half_size {
        return None;
    }
    let big = F::from(1.0e6);
    // Signed distance to the carriageway (negative inside): the union of the
    // strips along x and y (each only as far as its arms go) and the
    // rounded fillets at corners where two arms meet.
    let strip = |lat: F, along: F, plus: bool, minus: bool| -> F {
        let across = lat.abs() - half_road;
        match (plus, minus) {
            (true, true) => across,
            (true, false) => across.max(-along - half_road),
            (false, true) => across.max(along - half_road),
            (false, false) => big,
        }
    };
    let mut sd = strip(q[1], q[0], arms[0], arms[2]).min(strip(q[0], q[1], arms[1], arms[3]));
    let x_arm = if q[0] >= F::from(0.0) {
        arms[0]
    } else {
        arms[2]
    };
    let y_arm = if q[1] >= F::from(0.0) {
        arms[1]
    } else {
        arms[3]
    };
    if x_arm && y_arm {
        let (dx, dy) = (ax - half_size, ay - half_size);
        sd = sd.min(corner_radius - (dx * dx + dy * dy).sqrt());
    }
    Some((half_road + sd).max(F::from(0.0)))
}

/// The float operations [`junction_offset`] needs.
pub trait Float:
    Copy
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Neg<Output = Self>
{
    fn from(x: f64) -> Self;
    fn abs(self) -> Self;
    fn sqrt(self) -> Self;
    fn max(self, other: Self) -> Self;
    fn min(self, other: Self) -> Self;
}

impl Float for f64 {
    fn from(x: f64) -> Self {
        x
    }
    fn abs(self) -> Self {
        f64::abs(self)
    }
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    fn max(self, other: Self) -> Self {
        f64::max(self, other)
    }
    fn min(self, other: Self) -> Self {
        f64::min(self, other)
    }
}

impl Float for f32 {
    fn from(x: f64) -> Self {
        x as f32
    }
    fn abs(self) -> Self {
        f32::abs(self)
    }
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    fn max(self, other: Self) -> Self {
        f32::max(self, other)
    }
    fn min(self, other: Self) -> Self {
        f32::min(self, other)
    }
}

/// One piece of the network's ground: a marked street (straight or curved
/// corner) or an unmarked junction square.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RoadPiece {
    Street(Segment),
    Junction(Junction),
}

impl RoadPiece {
    /// Centre and radius of a circle that holds the piece's carriageway.
    pub fn bounds(&self) -> ([f64; 2], f64) {
        match self {
            RoadPiece::Street(seg) => {
                let (mid, _) = seg.pose_at(seg.length / 2.0);
                (mid, seg.length / 2.0 + 1e-6)
            }
            RoadPiece::Junction(j) => (j.centre, j.half_size * std::f64::consts::SQRT_2),
        }
    }

    /// Lateral offset of `p` on this piece, if it lies in the piece's slice.
    pub fn ground_offset(&self, p: [f64; 2], half_road: f64) -> Option<f64> {
        match self {
            RoadPiece::Street(seg) => seg.locate(p).map(|l| l.d.abs()),
            RoadPiece::Junction(j) => j.ground_offset(p, half_road),
        }
    }
}

/// A junction a route passes through.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RouteJunction {
    pub centre: [f64; 2],
    /// Route arc length at the junction's entry and exit mouths.
    pub s_entry: f64,
    pub s_exit: f64,
    pub exit: Exit,
    /// How many exits were legal (2 at a T-junction, 3 at a four-way).
    pub legal_exits: u8,
}

/// A drive through the town: the route as a [`Track`] and its junctions.
#[derive(Debug, Clone, PartialEq)]
pub struct Route {
    pub track: Track,
    pub junctions: Vec<RouteJunction>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum NodeKind {
    Junction,
    /// Two streets at right angles: a curve of this centreline radius.
    Corner(f64),
    /// Two streets in line: the road just continues.
    Through,
}

/// The generated town.
#[derive(Debug, Clone, PartialEq)]
pub struct Town {
    pub track_config: TrackConfig,
    pub config: TownConfig,
    /// Node coordinates along x and y.
    pub xs: Vec<f64>,
    pub ys: Vec<f64>,
    /// `arms[j * nx + i]`: streets leaving node (i, j), in [`DIRS`] order.
    arms: Vec<[bool; 4]>,
    kinds: Vec<NodeKind>,
    /// Every piece of ground, streets first, then junction squares.
    pub pieces: Vec<RoadPiece>,
}

impl Town {
    /// Generates a town. `config` must have passed [`TownConfig::validate`].
    pub fn generate(track_config: &TrackConfig, config: &TownConfig, rng: &mut Rng) -> Town {
        let (bx, by) = (config.blocks_x as usize, config.blocks_y as usize);
        let (nx, ny) = (bx + 1, by + 1);
        let mut axis = |n: usize| {
            let mut v = vec![0.0];
            for _ in 0..n {
                let last = *v.last().expect("non-empty");
                v.push(last + rng.range(config.block_min_m, config.block_max_m));
            }
            v
        };
        let xs = axis(bx);
        let ys = axis(by);
        let mut arms = vec![[false; 4]; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let a = &mut arms[j * nx + i];
                a[0] = i + 1 < nx;
                a[1] = j + 1 < ny;
                a[2] = i > 0;
                a[3] = j > 0;
            }
        }
        // Interior streets (not on the outer ring), each named by its
        // western / northern node and direction 0 (+x) or 1 (+y).
        let mut interior: Vec<(usize, usize, usize)> = Vec::new();
        for j in 1..ny - 1 {
            for i in 0..nx - 1 {
                interior.push((i, j, 0));
            }
        }
        for j in 0..ny - 1 {
            for i in 1..nx - 1 {
                interior.push((i, j, 1));
            }
        }
        rng.shuffle(&mut interior);
        for (i, j, k) in interior {
            if !rng.chance(config.removed_street_fraction) {
                continue;
            }
            let a = j * nx + i;
            let b = (j + DIRS[k][1] as usize) * nx + i + DIRS[k][0] as usize;
            let degree = |n: usize, arms: &[[bool; 4]]| arms[n].iter().filter(|&&x| x).count();
            if degree(a, &arms) <= 2 || degree(b, &arms) <= 2 {
                continue;
            }
            let mut trial = arms.clone();
            trial[a][k] = false;
            trial[b][k + 2] = false;
            let junctions = trial
                .iter()
                .filter(|a| a.iter().filter(|&&x| x).count() >= 3);
            if junctions.count() > 0 && connected(&trial, nx, ny) {
                arms = trial;
            }
        }
        let kinds: Vec<NodeKind> = arms
            .iter()
            .map(|a| {
                let degree = a.iter().filter(|&&x| x).count();
                if degree >= 3 {
                    NodeKind::Junction
                } else if a[0] == a[2] {
                    NodeKind::Through
                } else {
                    NodeKind::Corner(rng.range(track_config.radius_min, track_config.radius_max))
                }
            })
            .collect();
        let mut town = Town {
            track_config: track_config.clone(),
            config: config.clone(),
            xs,
            ys,
            arms,
            kinds,
            pieces: Vec::new(),
        };
        town.pieces = town.build_pieces();
        town
    }

    fn nx(&self) -> usize {
        self.xs.len()
    }

    fn node_pos(&self, n: usize) -> [f64; 2] {
        [self.xs[n % self.nx()], self.ys[n / self.nx()]]
    }

    fn neighbour(&self, n: usize, k: usize) -> usize {
        let (i, j) = ((n % self.nx()) as i32, (n / self.nx()) as i32);
        ((j + DIRS[k][1]) as usize) * self.nx() + (i + DIRS[k][0]) as usize
    }

    /// How far from a node its streets start.
    fn mouth(&self, n: usize) -> f64 {
        match self.kinds[n] {
            NodeKind::Junction => self.config.junction_half_size(&self.track_config),
            NodeKind::Corner(r) => r,
            NodeKind::Through => 0.0,
        }
    }

    /// The straight street leaving node `n` in direction `k`, mouth to mouth.
    fn street(&self, n: usize, k: usize, s0: f64) -> Segment {
        let m = self.neighbour(n, k);
        let (p, q) = (self.node_pos(n), self.node_pos(m));
        let d = DIRS[k].map(|x| x as f64);
        let (ma, mb) = (self.mouth(n), self.mouth(m));
        let length = ((q[0] - p[0]) * d[0] + (q[1] - p[1]) * d[1]) - ma - mb;
        Segment {
            start: [p[0] + d[0] * ma, p[1] + d[1] * ma],
            start_yaw: dir_yaw(k),
            length,
            s0,
            curvature: 0.0,
        }
    }

    /// The quarter circle of centreline radius `r` that enters node `n`
    /// heading `k_in` and leaves it heading `k_out` (a 90-degree turn).
    fn turn(&self, n: usize, k_in: usize, k_out: usize, r: f64, s0: f64) -> Segment {
        let p = self.node_pos(n);
        let d = DIRS[k_in].map(|x| x as f64);
        let sign = if k_out == (k_in + 1) % 4 { 1.0 } else { -1.0 };
        Segment {
            start: [p[0] - d[0] * r, p[1] - d[1] * r],
            start_yaw: dir_yaw(k_in),
            length: r * std::f64::consts::FRAC_PI_2,
            s0,
            curvature: sign / r,
        }
    }

    fn build_pieces(&self) -> Vec<RoadPiece> {
        let mut pieces = Vec::new();
        let n_nodes = self.arms.len();
        for n in 0..n_nodes {
            for k in [0, 1] {
                if self.arms[n][k] {
                    pieces.push(RoadPiece::Street(self.street(n, k, 0.0)));
                }
            }
        }
        for n in 0..n_nodes {
            match self.kinds[n] {
                NodeKind::Corner(r) => {
                    let k_out = (0..4).find(|&k| self.arms[n][k]).expect("two arms");
                    let other = (k_out + 1..4).find(|&k| self.arms[n][k]).expect("two arms");
                    // Enter against one arm's direction, leave along the other.
                    pieces.push(RoadPiece::Street(self.turn(
                        n,
                        (other + 2) % 4,
                        k_out,
                        r,
                        0.0,
                    )));
                }
                NodeKind::Junction => pieces.push(RoadPiece::Junction(Junction {
                    centre: self.node_pos(n),
                    arms: self.arms[n],
                    half_size: self.config.junction_half_size(&self.track_config),
                    corner_radius: self.config.corner_radius_m,
                })),
                NodeKind::Through => {}
            }
        }
        pieces
    }

    /// Number of junctions with three and with four streets.
    pub fn junction_counts(&self) -> (usize, usize) {
        let degree = |a: &[bool; 4]| a.iter().filter(|&&x| x).count();
        let t = self.arms.iter().filter(|a| degree(a) == 3).count();
        let x = self.arms.iter().filter(|a| degree(a) == 4).count();
        (t, x)
    }

    /// Smallest lateral offset of `p` over every piece (how far it is from
    /// the nearest carriageway centre, junctions included), if any piece's
    /// slice holds it.
    pub fn ground_offset(&self, p: [f64; 2]) -> Option<f64> {
        let half_road = self.track_config.half_road();
        self.pieces
            .iter()
            .filter_map(|piece| piece.ground_offset(p, half_road))
            .min_by(f64::total_cmp)
    }

    /// Whether `p` is on a carriageway (road or junction, not sidewalk).
    pub fn on_road(&self, p: [f64; 2]) -> bool {
        self.ground_offset(p)
            .is_some_and(|d| d <= self.track_config.half_road())
    }

    /// A drive of at least `min_length` metres: from the mouth of a random
    /// street, choosing at every junction one of the legal exits (not back)
    /// uniformly at random. Corners and through-nodes have one way on.
    pub fn route(&self, min_length: f64, rng: &mut Rng) -> Route {
        let streets: Vec<(usize, usize)> = (0..self.arms.len())
            .flat_map(|n| (0..4).map(move |k| (n, k)))
            .filter(|&(n, k)| self.arms[n][k])
            .collect();
        let (node, k) = streets[rng.below(streets.len())];
        let mut route = Route {
            track: Track {
                config: self.track_config.clone(),
                segments: Vec::new(),
            },
            junctions: Vec::new(),
        };
        self.drive_on(&mut route, node, k, |s0, _| s0 >= min_length, rng);
        route
    }

    /// The route `route` becomes when the car leaves its junction `index`
    /// heading `k_out` (a direction in [`DIRS`] order) instead of by the
    /// route's exit: the same road up to the junction's entry, then the
    /// street taken, and on from there as [`Town::route`] drives (every
    /// later exit drawn at random), until `junctions_after` more junctions
    /// and `tail_m` metres past the last of them, and at least `min_length`.
    /// What a CARLA car without a command does: its planner draws the next
    /// exit wherever it is. None when `k_out` is no street of that junction,
    /// or the way the route came in.
    pub fn reroute(
        &self,
        route: &Route,
        index: usize,
        k_out: usize,
        turns: RerouteLength,
        rng: &mut Rng,
    ) -> Option<Route> {
        let j = route.junctions.get(index)?;
        let node = (0..self.arms.len()).find(|&n| {
            let p = self.node_pos(n);
            (p[0] - j.centre[0]).abs() < 1e-6 && (p[1] - j.centre[1]).abs() < 1e-6
        })?;
        let (_, yaw) = route.track.pose_at(j.s_entry);
        let k_in = (yaw / std::f64::consts::FRAC_PI_2).round().rem_euclid(4.0) as usize;
        if k_out > 3 || !self.arms[node][k_out] || k_out == (k_in + 2) % 4 {
            return None;
        }
        let mut segments: Vec<Segment> = route
            .track
            .segments
            .iter()
            .filter(|seg| seg.s0 < j.s_entry - 1e-9)
            .copied()
            .collect();
        let (piece, junction) = self.junction_piece(node, k_in, k_out, j.s_entry);
        segments.push(piece);
        let mut out = Route {
            track: Track {
                config: self.track_config.clone(),
                segments,
            },
            junctions: route.junctions[..index].to_vec(),
        };
        out.junctions.push(junction);
        let first_after = index + 1;
        let done = |s0: f64, junctions: &[RouteJunction]| {
            s0 >= turns.min_length
                && junctions.len() >= first_after + turns.junctions_after
                && junctions
                    .get((first_after + turns.junctions_after).saturating_sub(1))
                    .is_some_and(|last| s0 >= last.s_exit + turns.tail_m)
        };
        self.drive_on(&mut out, node, k_out, done, rng);
        Some(out)
    }

    /// The square piece of junction `node` entered heading `k_in` and left
    /// heading `k_out` (a legal exit), starting at route arc length `s0`.
    fn junction_piece(
        &self,
        node: usize,
        k_in: usize,
        k_out: usize,
        s0: f64,
    ) -> (Segment, RouteJunction) {
        let exits = self.legal_exits(node, k_in);
        let exit = exits
            .iter()
            .find(|&&(_, k)| k == k_out)
            .map_or(Exit::Straight, |&(e, _)| e);
        let c = self.config.junction_half_size(&self.track_config);
        let piece = if exit == Exit::Straight {
            let p = self.node_pos(node);
            let d = DIRS[k_in].map(|x| x as f64);
            Segment {
                start: [p[0] - d[0] * c, p[1] - d[1] * c],
                start_yaw: dir_yaw(k_in),
                length: 2.0 * c,
                s0,
                curvature: 0.0,
            }
        } else {
            self.turn(node, k_in, k_out, c, s0)
        };
        let junction = RouteJunction {
            centre: self.node_pos(node),
            s_entry: s0,
            s_exit: piece.end_s(),
            exit,
            legal_exits: exits.len() as u8,
        };
        (piece, junction)
    }

    /// The legal exits of junction `node` entered heading `k_in`, in a
    /// fixed order (so that a draw among them is reproducible).
    fn legal_exits(&self, node: usize, k_in: usize) -> Vec<(Exit, usize)> {
        [
            (Exit::Left, (k_in + 3) % 4),
            (Exit::Straight, k_in),
            (Exit::Right, (k_in + 1) % 4),
        ]
        .into_iter()
        .filter(|&(_, j)| self.arms[node][j])
        .collect()
    }

    /// Extends `route` from node `node` along street direction `k` until
    /// `done(route length, junctions)` holds after a street: corners and
    /// through-nodes have one way on, every junction's exit is drawn from
    /// `rng` among its legal ones.
    fn drive_on(
        &self,
        route: &mut Route,
        mut node: usize,
        mut k: usize,
        done: impl Fn(f64, &[RouteJunction]) -> bool,
        rng: &mut Rng,
    ) {
        let mut s0 = route.track.length();
        loop {
            let street = self.street(node, k, s0);
            s0 = street.end_s();
            if street.length > 0.0 {
                route.track.segments.push(street);
            }
            node = self.neighbour(node, k);
            if done(s0, &route.junctions) {
                break;
            }
            let k_in = k;
            match self.kinds[node] {
                NodeKind::Through => {}
                NodeKind::Corner(r) => {
                    k = (0..4)
                        .find(|&j| self.arms[node][j] && j != (k_in + 2) % 4)
                        .expect("a corner has two arms");
                    let arc = self.turn(node, k_in, k, r, s0);
                    s0 = arc.end_s();
                    route.track.segments.push(arc);
                }
                NodeKind::Junction => {
                    let exits = self.legal_exits(node, k_in);
                    let (_, k_out) = exits[rng.below(exits.len())];
                    let (piece, junction) = self.junction_piece(node, k_in, k_out, s0);
                    s0 = piece.end_s();
                    route.track.segments.push(piece);
                    route.junctions.push(junction);
                    k = k_out;
                }
            }
        }
    }
}

/// How far [`Town::reroute`] extends a route past the junction it leaves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RerouteLength {
    /// The new route is at least this long, metres.
    pub min_length: f64,
    /// Junctions it must pass after the one left.
    pub junctions_after: usize,
    /// Road past the last of those, metres.
    pub tail_m: f64,
}

/// Whether every node is reachable from node 0 over `arms`.
fn connected(arms: &[[bool; 4]], nx: usize, ny: usize) -> bool {
    let mut seen = vec![false; nx * ny];
    let mut stack = vec![0usize];
    seen[0] = true;
    while let Some(n) = stack.pop() {
        let (i, j) = ((n % nx) as i32, (n / nx) as i32);
        for (k, d) in DIRS.iter().enumerate() {
            if arms[n][k] {
                let m = ((j + d[1]) as usize) * nx + (i + d[0]) as usize;
                if !seen[m] {
                    seen[m] = true;
                    stack.push(m);
                }
            }
        }
    }
    seen.into_iter().all(|x| x)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn town(seed: u64) -> Town {
        let track = TrackConfig::default();
        let cfg = TownConfig::default();
        cfg.validate(&track).unwrap();
        Town::generate(&track, &cfg, &mut Rng::new(seed))
    }

    #[test]
    fn towns_have_t_and_four_way_junctions_and_stay_connected() {
        let (mut t, mut x) = (0, 0);
        for seed in 0..20 {
            let town = town(seed);
            let (tj, xj) = town.junction_counts();
            assert!(tj + xj > 0, "seed {seed}: no junction");
            assert!(connected(&town.arms, town.xs.len(), town.ys.len()));
            for a in &town.arms {
                assert!(a.iter().filter(|&&x| x).count() >= 2, "a dead end");
            }
            t += tj;
            x += xj;
        }
        assert!(t > 20 && x > 5, "{t} T-junctions, {x} four-way junctions");
    }

    #[test]
    fn routes_are_continuous_and_choose_among_legal_exits() {
        let mut exits = [0usize; 3];
        for seed in 0..20 {
            let town = town(seed);
            let route = town.route(1500.0, &mut Rng::new(seed + 100));
            assert!(route.track.length() >= 1500.0);
            for pair in route.track.segments.windows(2) {
                let (end, yaw) = pair[0].pose_at(pair[0].length);
                assert!((end[0] - pair[1].start[0]).abs() < 1e-9, "{pair:?}");
                assert!((end[1] - pair[1].start[1]).abs() < 1e-9, "{pair:?}");
                let dyaw = (yaw - pair[1].start_yaw).rem_euclid(std::f64::consts::TAU);
                assert!(dyaw.min(std::f64::consts::TAU - dyaw) < 1e-9);
                assert!((pair[0].end_s() - pair[1].s0).abs() < 1e-9);
            }
            assert!(route.junctions.len() >= 5, "seed {seed}");
            for j in &route.junctions {
                assert!(j.legal_exits == 2 || j.legal_exits == 3);
                exits[j.exit as usize] += 1;
            }
        }
        // Every kind of exit is taken, in rough proportion.
        assert!(exits.iter().all(|&n| n > 30), "{exits:?}");
    }

    /// The right lane of every route stays on the carriageway, through
    /// junctions and corners: lanes connect.
    #[test]
    fn the_right_lane_of_a_route_is_road_everywhere() {
        for seed in 0..10 {
            let town = town(seed);
            let route = town.route(2000.0, &mut Rng::new(seed));
            let cfg = &town.track_config;
            let mut s = 0.0;
            while s < route.track.length() {
                for d in [0.0, cfg.right_lane_offset(), cfg.lane_width - 0.05] {
                    let (p, _) = route.track.point_at(s, d);
                    assert!(
                        town.on_road(p),
                        "seed {seed}: s {s:.1} d {d} at {p:?} is off road"
                    );
                }
                s += 0.5;
            }
        }
    }

    /// Streets meet the junction squares exactly at their sides, and no two
    /// pieces claim the same carriageway (except where they join).
    #[test]
    fn pieces_join_at_mouths_and_do_not_overlap() {
        for seed in 0..10 {
            let town = town(seed);
            let half_road = town.track_config.half_road();
            let c = town.config.junction_half_size(&town.track_config);
            for piece in &town.pieces {
                if let RoadPiece::Street(seg) = piece {
                    assert!(seg.length >= MIN_STREET_M - 1e-9 || seg.curvature != 0.0);
                    if seg.curvature != 0.0 {
                        continue;
                    }
                    // Each end of a straight street is at a junction's side,
                    // a corner curve's end, or a through-node.
                    for u in [0.0, seg.length] {
                        let (p, _) = seg.pose_at(u);
                        let on_junction_side = town.pieces.iter().any(|other| match other {
                            RoadPiece::Junction(j) => {
                                let (dx, dy) = (p[0] - j.centre[0], p[1] - j.centre[1]);
                                ((dx.abs() - c).abs() < 1e-9 && dy.abs() < 1e-9)
                                    || ((dy.abs() - c).abs() < 1e-9 && dx.abs() < 1e-9)
                            }
                            RoadPiece::Street(o) if o != seg => {
                                let (a, _) = o.pose_at(0.0);
                                let (b, _) = o.pose_at(o.length);
                                [a, b].iter().any(|q| {
                                    (q[0] - p[0]).abs() < 1e-9 && (q[1] - p[1]).abs() < 1e-9
                                })
                            }
                            _ => false,
                        });
                        assert!(on_junction_side, "seed {seed}: {seg:?} ends loose at {p:?}");
                    }
                }
            }
            // Sample the carriageway of each piece away from its ends: no
            // other piece may call that point road.
            for (i, piece) in town.pieces.iter().enumerate() {
                let RoadPiece::Street(seg) = piece else {
                    continue;
                };
                let mut u = 1.0;
                while u < seg.length - 1.0 {
                    for d in [-half_road + 0.1, 0.0, half_road - 0.1] {
                        let ([x, y], yaw) = seg.pose_at(u);
                        let p = [x - d * yaw.sin(), y + d * yaw.cos()];
                        for (k, other) in town.pieces.iter().enumerate() {
                            if k == i {
                                continue;
                            }
                            if let Some(o) = other.ground_offset(p, half_road) {
                                assert!(
                                    o > half_road,
                                    "seed {seed}: pieces {i} and {k} overlap at {p:?}"
                                );
                            }
                        }
                    }
                    u += 1.0;
                }
            }
        }
    }

    #[test]
    fn junction_curbs_round_the_corners_and_close_a_t() {
        let j = Junction {
            centre: [0.0, 0.0],
            arms: [true, true, true, false],
            half_size: 9.5,
            corner_radius: 6.0,
        };
        let h = 3.5;
        // Centre and the open arms are road.
        assert_eq!(j.ground_offset([0.0, 0.0], h), Some(0.0));
        assert!(j.ground_offset([9.0, 0.0], h).unwrap() <= h);
        // The corner between +x and +y is rounded: just outside the 3.5 m
        // strips but inside the fillet is road; the corner point is sidewalk.
        assert!(j.ground_offset([4.5, 4.5], h).unwrap() <= h);
        let corner = j.ground_offset([8.0, 8.0], h).unwrap();
        assert!(corner > h, "{corner}");
        // The closed -y side: a straight curb at 3.5 m, sidewalk behind it.
        let closed = j.ground_offset([5.0, -5.0], h).unwrap();
        assert!((closed - 5.0).abs() < 1e-9, "{closed}");
        assert!(j.ground_offset([0.0, -5.0], h).unwrap() > h);
        // Continuity with the +x street at the square's side.
        assert!((j.ground_offset([9.5, 2.0], h).unwrap() - 2.0).abs() < 1e-9);
        assert!((j.ground_offset([9.5, 5.0], h).unwrap() - 5.0).abs() < 1e-9);
        assert_eq!(j.ground_offset([10.0, 0.0], h), None);
    }

    /// A route re-planned at a junction through another exit keeps the road
    /// up to the junction, leaves it by the street asked for, stays
    /// continuous with its right lane on the road, and goes through the
    /// junctions and the tail asked for; the way back and a closed side are
    /// refused.
    #[test]
    fn a_rerouted_route_continues_from_the_street_taken() {
        let (mut taken, mut refused) = (0, 0);
        for seed in 0..10 {
            let town = town(seed);
            let route = town.route(600.0, &mut Rng::new(seed + 7));
            for (index, j) in route.junctions.iter().enumerate().take(3) {
                let node = (0..town.arms.len())
                    .find(|&n| town.node_pos(n) == j.centre)
                    .expect("a node");
                let (_, yaw) = route.track.pose_at(j.s_entry);
                let k_in = (yaw / std::f64::consts::FRAC_PI_2).round().rem_euclid(4.0) as usize;
                for k_out in 0..4 {
                    let turns = RerouteLength {
                        min_length: 0.0,
                        junctions_after: 2,
                        tail_m: 40.0,
                    };
                    let new = town.reroute(&route, index, k_out, turns, &mut Rng::new(seed));
                    if !town.arms[node][k_out] || k_out == (k_in + 2) % 4 {
                        assert!(new.is_none(), "seed {seed}: junction {index} side {k_out}");
                        refused += 1;
                        continue;
                    }
                    let new = new.expect("a legal exit");
                    // The same road and junctions up to this one.
                    assert_eq!(new.junctions[..index], route.junctions[..index]);
                    let before = route
                        .track
                        .segments
                        .iter()
                        .filter(|g| g.s0 < j.s_entry - 1e-9);
                    assert!(before.zip(&new.track.segments).all(|(a, b)| a == b));
                    // Left by the street asked for, then through the rest.
                    let nj = new.junctions[index];
                    assert_eq!((nj.centre, nj.s_entry), (j.centre, j.s_entry));
                    let (_, out_yaw) = new.track.pose_at(nj.s_exit + 0.5);
                    let k = (out_yaw / std::f64::consts::FRAC_PI_2)
                        .round()
                        .rem_euclid(4.0);
                    assert_eq!(k as usize, k_out, "seed {seed}: junction {index}");
                    assert!(new.junctions.len() >= index + 3);
                    assert!(new.track.length() >= new.junctions[index + 2].s_exit + 40.0);
                    for pair in new.track.segments.windows(2) {
                        let (end, _) = pair[0].pose_at(pair[0].length);
                        assert!((end[0] - pair[1].start[0]).abs() < 1e-9, "{pair:?}");
                        assert!((end[1] - pair[1].start[1]).abs() < 1e-9, "{pair:?}");
                    }
                    let mut s = j.s_entry;
                    while s < new.track.length() {
                        let (p, _) = new.track.point_at(s, town.track_config.right_lane_offset());
                        assert!(town.on_road(p), "seed {seed}: s {s:.1} off road");
                        s += 1.0;
                    }
                    taken += 1;
                }
            }
        }
        assert!(
            taken > 40 && refused > 20,
            "{taken} taken, {refused} refused"
        );
    }

    #[test]
    fn a_grid_without_junctions_is_refused() {
        let track = TrackConfig::default();
        let cfg = TownConfig {
            blocks_x: 1,
            blocks_y: 1,
            ..TownConfig::default()
        };
        let msg = cfg.validate(&track).unwrap_err();
        assert!(
            msg.starts_with("blocks_x ") && msg.contains("no junction"),
            "{msg}"
        );
        let small = TownConfig {
            block_min_m: 20.0,
            ..TownConfig::default()
        };
        assert!(small
            .validate(&track)
            .unwrap_err()
            .starts_with("block_min_m "));
    }
}
