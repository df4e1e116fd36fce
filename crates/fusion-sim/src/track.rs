//! Procedural town roads: a chain of straights and 90-degree curves.
//!
//! The road is two lanes (one each way) between raised sidewalks. Headings
//! stay within 90 degrees of the start heading (a right turn is always
//! followed, some straight later, by a left turn and vice versa), so the
//! road climbs like a staircase through the town and never crosses itself,
//! the way a route through CARLA's grid towns does.
//!
//! Geometry is in CARLA's convention (x forward at yaw 0, y right, yaw in
//! radians growing towards +y): positive curvature is a right turn. The
//! signed lateral offset `d` of a point is positive to the right of the
//! centreline, in the direction of travel.

use serde::{Deserialize, Serialize};

use crate::rng::Rng;

/// Shape of the generated road network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackConfig {
    /// Width of one lane, metres (CARLA's town lanes are about 3.5 m).
    pub lane_width: f64,
    /// Width of each sidewalk, metres.
    pub sidewalk_width: f64,
    /// Height of the sidewalk above the road (the curb), metres.
    pub curb_height: f64,
    /// Length range of straights between turns, metres.
    pub straight_min: f64,
    pub straight_max: f64,
    /// Centreline radius range of the 90-degree turns, metres.
    pub radius_min: f64,
    pub radius_max: f64,
}

impl Default for TrackConfig {
    fn default() -> Self {
        TrackConfig {
            lane_width: 3.5,
            sidewalk_width: 3.0,
            curb_height: 0.15,
            straight_min: 35.0,
            straight_max: 90.0,
            radius_min: 11.0,
            radius_max: 22.0,
        }
    }
}

impl TrackConfig {
    /// Half the width of the carriageway: the curb's lateral offset.
    pub fn half_road(&self) -> f64 {
        self.lane_width
    }

    /// Lateral offset of the right lane's centre (where the expert drives).
    pub fn right_lane_offset(&self) -> f64 {
        self.lane_width / 2.0
    }

    /// Checks ranges; returns the name of the offending field.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("lane_width", self.lane_width),
            ("sidewalk_width", self.sidewalk_width),
            ("curb_height", self.curb_height),
            ("straight_min", self.straight_min),
            ("radius_min", self.radius_min),
        ];
        for (name, v) in positive {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("{name} must be positive, got {v}"));
            }
        }
        if self.straight_max < self.straight_min {
            return Err(format!(
                "straight_max ({}) is below straight_min ({})",
                self.straight_max, self.straight_min
            ));
        }
        if self.radius_max < self.radius_min {
            return Err(format!(
                "radius_max ({}) is below radius_min ({})",
                self.radius_max, self.radius_min
            ));
        }
        if self.radius_min < self.half_road() + self.sidewalk_width + 1.0 {
            return Err(format!(
                "radius_min ({}) must exceed lane_width + sidewalk_width + 1 m so the inner sidewalk fits",
                self.radius_min
            ));
        }
        Ok(())
    }
}

/// Direction of a turn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Turn {
    Left,
    Right,
}

/// One piece of centreline: a straight (`curvature == 0`) or a circular arc.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// Start point and heading.
    pub start: [f64; 2],
    pub start_yaw: f64,
    /// Arc length, metres.
    pub length: f64,
    /// Arc length of the track at the segment's start.
    pub s0: f64,
    /// 1/radius, positive for right turns, 0 for straights.
    pub curvature: f64,
}

/// Where a point lies relative to one segment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalCoords {
    /// Arc length along the whole track.
    pub s: f64,
    /// Signed lateral offset from the centreline, positive to the right.
    pub d: f64,
}

impl Segment {
    pub fn turn(&self) -> Option<Turn> {
        if self.curvature > 0.0 {
            Some(Turn::Right)
        } else if self.curvature < 0.0 {
            Some(Turn::Left)
        } else {
            None
        }
    }

    pub fn end_s(&self) -> f64 {
        self.s0 + self.length
    }

    /// Centreline point and heading at local arc length `u` (0..=length).
    pub fn pose_at(&self, u: f64) -> ([f64; 2], f64) {
        let yaw = self.start_yaw + self.curvature * u;
        let [x0, y0] = self.start;
        if self.curvature == 0.0 {
            ([x0 + u * yaw.cos(), y0 + u * yaw.sin()], yaw)
        } else {
            let k = self.curvature;
            let x = x0 + (yaw.sin() - self.start_yaw.sin()) / k;
            let y = y0 - (yaw.cos() - self.start_yaw.cos()) / k;
            ([x, y], yaw)
        }
    }

    /// Centre of the arc (None for straights).
    pub fn arc_centre(&self) -> Option<[f64; 2]> {
        (self.curvature != 0.0).then(|| {
            let r = 1.0 / self.curvature;
            [
                self.start[0] - r * self.start_yaw.sin(),
                self.start[1] + r * self.start_yaw.cos(),
            ]
        })
    }

    /// Local coordinates of `p` if it lies in this segment's slice of the
    /// plane (between the perpendiculars at its two ends).
    pub fn locate(&self, p: [f64; 2]) -> Option<LocalCoords> {
        let dx = p[0] - self.start[0];
        let dy = p[1] - self.start[1];
        let (sy, cy) = self.start_yaw.sin_cos();
        if self.curvature == 0.0 {
            let u = dx * cy + dy * sy;
            (0.0..=self.length).contains(&u).then(|| LocalCoords {
                s: self.s0 + u,
                d: -dx * sy + dy * cy,
            })
        } else {
            let c = self.arc_centre()?;
            let (vx, vy) = (p[0] - c[0], p[1] - c[1]);
            let (ax, ay) = (self.start[0] - c[0], self.start[1] - c[1]);
            let cross = ax * vy - ay * vx;
            let dot = ax * vx + ay * vy;
            let angle = cross.atan2(dot);
            let u = angle / self.curvature;
            if !(0.0..=self.length).contains(&u) {
                return None;
            }
            let r = (vx * vx + vy * vy).sqrt();
            let radius = 1.0 / self.curvature.abs();
            Some(LocalCoords {
                s: self.s0 + u,
                d: self.curvature.signum() * (radius - r),
            })
        }
    }
}

/// A generated road: its segments in driving order.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    pub config: TrackConfig,
    pub segments: Vec<Segment>,
}

impl Track {
    /// Generates a road of at least `min_length` metres. Starts at the origin
    /// heading along +x with a straight.
    pub fn generate(config: &TrackConfig, min_length: f64, rng: &mut Rng) -> Track {
        let mut segments = Vec::new();
        let mut start = [0.0, 0.0];
        let mut yaw = 0.0f64;
        let mut s0 = 0.0;
        // -1, 0, +1: heading is start - 90, start, start + 90 degrees.
        let mut heading_step = 0i32;
        let mut push =
            |length: f64, curvature: f64, start: &mut [f64; 2], yaw: &mut f64, s0: &mut f64| {
                let seg = Segment {
                    start: *start,
                    start_yaw: *yaw,
                    length,
                    s0: *s0,
                    curvature,
                };
                let (end, end_yaw) = seg.pose_at(length);
                *start = end;
                *yaw = end_yaw;
                *s0 += length;
                segments.push(seg);
            };
        while s0 < min_length {
            let straight = rng.range(config.straight_min, config.straight_max);
            push(straight, 0.0, &mut start, &mut yaw, &mut s0);
            let turn = match heading_step {
                1 => Turn::Left,
                -1 => Turn::Right,
                _ if rng.chance(0.5) => Turn::Right,
                _ => Turn::Left,
            };
            let radius = rng.range(config.radius_min, config.radius_max);
            let sign = if turn == Turn::Right { 1.0 } else { -1.0 };
            heading_step += sign as i32;
            push(
                radius * std::f64::consts::FRAC_PI_2,
                sign / radius,
                &mut start,
                &mut yaw,
                &mut s0,
            );
        }
        // End on a straight so the last curve has a run-out.
        push(config.straight_max, 0.0, &mut start, &mut yaw, &mut s0);
        Track {
            config: config.clone(),
            segments,
        }
    }

    pub fn length(&self) -> f64 {
        self.segments.last().map_or(0.0, |s| s.end_s())
    }

    /// Index of the segment containing track arc length `s` (clamped).
    pub fn segment_index_at(&self, s: f64) -> usize {
        let i = self.segments.partition_point(|seg| seg.end_s() < s);
        i.min(self.segments.len() - 1)
    }

    /// Centreline point and heading at track arc length `s` (clamped to the track).
    pub fn pose_at(&self, s: f64) -> ([f64; 2], f64) {
        let seg = &self.segments[self.segment_index_at(s)];
        seg.pose_at((s - seg.s0).clamp(0.0, seg.length))
    }

    /// Point at arc length `s`, offset `d` to the right, and the heading there.
    pub fn point_at(&self, s: f64, d: f64) -> ([f64; 2], f64) {
        let ([x, y], yaw) = self.pose_at(s);
        ([x - d * yaw.sin(), y + d * yaw.cos()], yaw)
    }

    /// Curvature at arc length `s`.
    pub fn curvature_at(&self, s: f64) -> f64 {
        self.segments[self.segment_index_at(s)].curvature
    }

    /// Local coordinates of `p` relative to the nearest piece of road,
    /// searching segments near `hint_s` first (within `window` metres of arc
    /// length) or all segments when `hint_s` is None.
    pub fn locate(&self, p: [f64; 2], hint_s: Option<f64>, window: f64) -> Option<LocalCoords> {
        let range = match hint_s {
            Some(s) => {
                let lo = self.segment_index_at(s - window);
                let hi = self.segment_index_at(s + window);
                lo..hi + 1
            }
            None => 0..self.segments.len(),
        };
        self.segments[range]
            .iter()
            .filter_map(|seg| seg.locate(p))
            .min_by(|a, b| a.d.abs().total_cmp(&b.d.abs()))
    }

    /// Arc lengths at which turns begin, with their direction.
    pub fn turns(&self) -> Vec<(f64, Turn)> {
        self.segments
            .iter()
            .filter_map(|s| s.turn().map(|t| (s.s0, t)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_join_continuously() {
        let mut rng = Rng::new(3);
        let track = Track::generate(&TrackConfig::default(), 1500.0, &mut rng);
        for pair in track.segments.windows(2) {
            let (end, yaw) = pair[0].pose_at(pair[0].length);
            assert!((end[0] - pair[1].start[0]).abs() < 1e-9);
            assert!((end[1] - pair[1].start[1]).abs() < 1e-9);
            assert!((yaw - pair[1].start_yaw).abs() < 1e-9);
            assert!((pair[0].end_s() - pair[1].s0).abs() < 1e-9);
        }
        assert!(track.length() >= 1500.0);
    }

    #[test]
    fn headings_stay_within_ninety_degrees_and_turns_alternate_sides() {
        let mut rng = Rng::new(11);
        let track = Track::generate(&TrackConfig::default(), 5000.0, &mut rng);
        for seg in &track.segments {
            let end_yaw = seg.start_yaw + seg.curvature * seg.length;
            assert!(end_yaw.abs() <= std::f64::consts::FRAC_PI_2 + 1e-9);
        }
        let turns = track.turns();
        assert!(turns.iter().any(|t| t.1 == Turn::Left));
        assert!(turns.iter().any(|t| t.1 == Turn::Right));
    }

    #[test]
    fn locate_inverts_point_at() {
        let mut rng = Rng::new(5);
        let track = Track::generate(&TrackConfig::default(), 800.0, &mut rng);
        for i in 0..400 {
            let s = i as f64 * 2.0 + 0.5;
            for d in [-6.0, -1.75, 0.0, 1.75, 6.0] {
                let (p, _) = track.point_at(s, d);
                let local = track.locate(p, Some(s), 30.0).expect("on the road");
                assert!((local.s - s).abs() < 1e-6, "s {s} d {d}: {local:?}");
                assert!((local.d - d).abs() < 1e-6, "s {s} d {d}: {local:?}");
            }
        }
    }
}
