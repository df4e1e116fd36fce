//! The timing loop shared by every measurement (and mirrored, line for line, by
//! `scripts/bench/torch_bench.py::measure`).

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

/// Per-step wall times of the timed loop.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Timing {
    /// Steps run during warm-up (not timed).
    pub warmup_steps: usize,
    /// Wall time of each timed step, seconds.
    pub step_s: Vec<f64>,
    /// Wall time of the whole timed loop, seconds.
    pub total_s: f64,
}

impl Timing {
    pub fn steps(&self) -> usize {
        self.step_s.len()
    }

    /// `q` in [0, 1] of the step times (nearest rank on the sorted list).
    pub fn quantile(&self, q: f64) -> f64 {
        quantile(&self.step_s, q)
    }
}

/// Nearest-rank quantile: `sorted[round(q * (n - 1))]`.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let i = (q.clamp(0.0, 1.0) * (v.len() - 1) as f64).round() as usize;
    v[i]
}

/// Runs `step` for at least one step and `warmup` seconds untimed, then until
/// `seconds` have passed and at least `min_steps` steps were timed.
pub fn measure<E>(
    warmup: f64,
    seconds: f64,
    min_steps: usize,
    mut step: impl FnMut() -> Result<(), E>,
) -> Result<Timing, E> {
    let warm = Duration::from_secs_f64(warmup);
    let t0 = Instant::now();
    let mut warmup_steps = 0;
    while warmup_steps == 0 || t0.elapsed() < warm {
        step()?;
        warmup_steps += 1;
    }
    let timed = Duration::from_secs_f64(seconds);
    let mut step_s = Vec::new();
    let start = Instant::now();
    while step_s.len() < min_steps || start.elapsed() < timed {
        let t = Instant::now();
        step()?;
        step_s.push(t.elapsed().as_secs_f64());
    }
    Ok(Timing {
        warmup_steps,
        step_s,
        total_s: start.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn measure_warms_up_then_times_at_least_min_steps() {
        let mut n = 0;
        let t = measure::<()>(0.0, 0.0, 3, || {
            n += 1;
            Ok(())
        })
        .unwrap();
        assert_eq!((t.warmup_steps, t.steps(), n), (1, 3, 4));
        assert!(t.total_s >= t.step_s.iter().sum::<f64>());
    }

    #[test]
    fn quantile_is_nearest_rank() {
        let v = [5.0, 1.0, 3.0, 2.0, 4.0];
        assert_eq!(quantile(&v, 0.5), 3.0);
        assert_eq!(quantile(&v, 0.9), 5.0);
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert!(quantile(&[], 0.5).is_nan());
    }
}
