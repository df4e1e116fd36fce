//! Statistics of steering labels: how hard a dataset's targets are to
//! predict (docs/simulator.md, "Label statistics").

use serde::Serialize;

use crate::sim::Record;

/// Width of the steer histogram's bins.
pub const BIN_WIDTH: f64 = 0.05;
/// Histogram range: |steer| beyond it falls in the outermost bins.
pub const HISTOGRAM_RANGE: f64 = 0.5;
/// "Driving straight": |steer| below this.
pub const STRAIGHT_BELOW: f64 = 0.05;
/// Lags of the autocorrelation, steps (0.1 s each).
pub const LAGS: [usize; 3] = [1, 5, 10];

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LabelStats {
    pub frames: usize,
    /// Bin edges (`bins + 1` values) and counts; the outermost bins also
    /// hold everything beyond the range.
    pub edges: Vec<f64>,
    pub counts: Vec<usize>,
    pub mean_abs_steer: f64,
    pub std_steer: f64,
    /// Fraction of frames with |steer| < 0.05.
    pub straight_fraction: f64,
    /// Fraction of frames whose steer is exactly 0 (they fall in the
    /// histogram's bin [0, 0.05)).
    pub zero_fraction: f64,
    /// Autocorrelation of steer (within episodes) at [`LAGS`].
    pub autocorrelation: Vec<(usize, f64)>,
    /// Mean |steer(t+1) - steer(t)| within episodes.
    pub mean_abs_step_change: f64,
    /// Fraction of frames where the autopilot's probes correct.
    pub probe_correction_rate: f64,
    /// Fraction of frames with steering noise injected.
    pub noise_fraction: f64,
}

/// Statistics of the `steer` labels of `episodes`.
pub fn label_stats(episodes: &[Vec<Record>]) -> LabelStats {
    let all: Vec<&Record> = episodes.iter().flatten().collect();
    let n = all.len().max(1) as f64;
    let bins = (2.0 * HISTOGRAM_RANGE / BIN_WIDTH).round() as usize;
    let edges: Vec<f64> = (0..=bins)
        .map(|i| -HISTOGRAM_RANGE + i as f64 * BIN_WIDTH)
        .collect();
    let mut counts = vec![0; bins];
    for r in &all {
        // A hair of slack so that values on an edge (0.2) land in the bin above it.
        let i = ((r.steer + HISTOGRAM_RANGE) / BIN_WIDTH + 1e-9).floor();
        counts[(i.max(0.0) as usize).min(bins - 1)] += 1;
    }
    let mean = all.iter().map(|r| r.steer).sum::<f64>() / n;
    let var = all.iter().map(|r| (r.steer - mean).powi(2)).sum::<f64>() / n;
    // Pearson correlation of the pairs (steer(t), steer(t + lag)) within episodes.
    let autocorrelation = LAGS
        .iter()
        .map(|&lag| {
            let pairs: Vec<(f64, f64)> = episodes
                .iter()
                .flat_map(|ep| ep.windows(lag + 1).map(|w| (w[0].steer, w[lag].steer)))
                .collect();
            let m = pairs.len().max(1) as f64;
            let (ma, mb) = pairs
                .iter()
                .fold((0.0, 0.0), |(a, b), p| (a + p.0 / m, b + p.1 / m));
            let (mut cov, mut va, mut vb) = (0.0, 0.0, 0.0);
            for &(a, b) in &pairs {
                cov += (a - ma) * (b - mb);
                va += (a - ma).powi(2);
                vb += (b - mb).powi(2);
            }
            (lag, cov / (va * vb).sqrt().max(1e-300))
        })
        .collect();
    let (mut change, mut steps) = (0.0, 0usize);
    for ep in episodes {
        for w in ep.windows(2) {
            change += (w[1].steer - w[0].steer).abs();
            steps += 1;
        }
    }
    let fraction = |f: &dyn Fn(&Record) -> bool| all.iter().filter(|r| f(r)).count() as f64 / n;
    LabelStats {
        frames: all.len(),
        edges,
        counts,
        mean_abs_steer: all.iter().map(|r| r.steer.abs()).sum::<f64>() / n,
        std_steer: var.sqrt(),
        straight_fraction: fraction(&|r| r.steer.abs() < STRAIGHT_BELOW),
        zero_fraction: fraction(&|r| r.steer == 0.0),
        autocorrelation,
        mean_abs_step_change: change / steps.max(1) as f64,
        probe_correction_rate: fraction(&|r| r.probe_correction != 0.0),
        noise_fraction: fraction(&|r| r.noise_active),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::LaneStatus;

    fn record(steer: f64, probe: f64) -> Record {
        Record {
            frame: 0,
            steer,
            executed_steer: steer,
            noise_active: false,
            throttle: 0.0,
            brake: 0.0,
            speed: 0.0,
            x: 0.0,
            y: 0.0,
            yaw_deg: 0.0,
            lane: LaneStatus {
                s: 0.0,
                lateral_offset_m: 0.0,
                heading_error_deg: 0.0,
                lane_departure: false,
                curb_contact: false,
            },
            probe_correction: probe,
        }
    }

    #[test]
    fn hand_computed_statistics() {
        // An alternating +-0.2 series: lag-1 autocorrelation -1, lag 10 +1.
        let ep: Vec<Record> = (0..40)
            .map(|i| record(if i % 2 == 0 { 0.2 } else { -0.2 }, 0.2))
            .collect();
        let s = label_stats(&[ep]);
        assert_eq!(s.frames, 40);
        assert!((s.autocorrelation[0].1 + 1.0).abs() < 1e-9, "{s:?}");
        assert!((s.autocorrelation[2].1 - 1.0).abs() < 1e-9, "{s:?}");
        assert!((s.mean_abs_step_change - 0.4).abs() < 1e-9);
        assert_eq!(s.straight_fraction, 0.0);
        assert_eq!(s.probe_correction_rate, 1.0);
        // 0.2 falls in the bin [0.2, 0.25), -0.2 in [-0.2, -0.15).
        let bin = |x: f64| ((x + HISTOGRAM_RANGE) / BIN_WIDTH + 1e-9).floor() as usize;
        assert_eq!(s.counts[bin(0.2)], 20);
        assert_eq!(s.counts[bin(-0.2)], 20);
        assert_eq!(s.counts.iter().sum::<usize>(), 40);
        // Straight driving: all in the two bins around zero, fraction 1.
        let s = label_stats(&[vec![
            record(0.01, 0.0),
            record(-0.02, 0.0),
            record(0.0, 0.0),
            record(0.0, 0.0),
        ]]);
        assert_eq!(s.straight_fraction, 1.0);
        assert_eq!(s.zero_fraction, 0.5);
        // An exact 0 lands in [0, 0.05), with the 0.01.
        assert_eq!(s.counts[bin(0.0)], 3);
        assert_eq!(s.probe_correction_rate, 0.0);
    }
}
