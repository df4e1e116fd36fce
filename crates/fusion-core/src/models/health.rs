//! Health signals of the frozen producers: numbers that say how far a
//! sensor's input looks from the ClearNoon training data, with no failure
//! label (issue 13). They are fitted on the clean training split of
//! fusion-train only and stored in the head's file (docs/weights.md).
//!
//! Seven signals, in this order ([`SIGNALS`]):
//!
//! | signal | from | raw value |
//! |---|---|---|
//! | `rgb_mahalanobis` | seg embedding `e` [64] | `ln(1 + D^2 / 64)`, `D^2 = (e - mu)^T P (e - mu)` |
//! | `seg_entropy` | seg decoder logits | mean per-pixel entropy of the class softmax (nats) |
//! | `rgb_appearance` | seg encoder conv1, conv2 activations `a` [96] | `ln(1 + D^2 / 96)` of their per-channel spatial means and stds |
//! | `depth_mahalanobis` | depth features `d` [5] | `ln(1 + D^2 / 5)` |
//! | `depth_invalid` | depth map | fraction of pixels at 0 (no return; nothing lies at 0 m) |
//! | `depth_far` | depth map | fraction of pixels at the far plane (>= 1, i.e. the clip) |
//! | `cross_sensor` | `d` given `e` | `ln(1 + D^2 / 5)` of the residual `r = d - (B e + c)` |
//!
//! `cross_sensor` is the one signal of the pair rather than of a sensor: it
//! asks whether the two sensors see the same scene. `B e + c` is the mean of
//! `d` given `e` under the joint Gaussian of the clean rows, `B = C_de P_e`
//! with `C_de` their cross-covariance and `P_e` the embedding's (regularised)
//! precision below; `r`'s own mean and precision are fitted on the same rows.
//! Each image of a swapped pair, or a depth frame frozen while the car moves,
//! looks clean on its own; together they do not (docs/models.md). It names no
//! sensor, so the health gate does not use it.
//!
//! `mu` and `P` (the precision, the inverse of the regularised covariance)
//! are fitted per sensor on the clean training rows: covariance
//! `S = (1 - a) C + a (tr(C) / d) I` with shrinkage `a = SHRINKAGE` towards a
//! scaled identity (Ledoit-Wolf style), so that a feature that barely varies in
//! ClearNoon (a nearly dead depth ReLU) cannot make `P` explode, plus `1e-6 I`
//! for an all-constant input. The log keeps the huge distances of a blank
//! image on a scale the head can use. Each raw signal is then standardised
//! with its mean and standard deviation over the same clean rows (std floored
//! at `STD_FLOOR`: a fraction that is always 0 in ClearNoon would otherwise
//! divide by zero) and clamped to `[-CLIP, CLIP]`, so that a far-out value
//! saturates the conditional network rather than dominating it.
//!
//! `rgb_appearance` follows Lee et al. (NeurIPS 2018, "A simple unified
//! framework for detecting out-of-distribution samples"): a Gaussian on the
//! frozen network's intermediate feature statistics. The first two encoder
//! convs respond to lighting, contrast and colour, what a new weather
//! changes and the 64-d embedding, trained for semantics, may discard
//! ([`crate::models::SegNet::embed_with_appearance`]).
//!
//! The producer-side *probes* (entropy, appearance statistics, invalid and
//! far fractions) need the images or the decoder, so they are cached beside
//! the features ([`crate::features::bank`]); the Mahalanobis distances are
//! computed by the head itself from its stored `mu` and `P`.

use candle_core::{Tensor, D};

use crate::error::{Error, Result};

/// Names of the health signals, in the order of the head's health vector.
pub const SIGNALS: [&str; 7] = [
    "rgb_mahalanobis",
    "seg_entropy",
    "rgb_appearance",
    "depth_mahalanobis",
    "depth_invalid",
    "depth_far",
    "cross_sensor",
];
/// Number of health signals.
pub const N_SIGNALS: usize = SIGNALS.len();
/// The RGB signals come first in [`SIGNALS`], then the depth signals, then
/// the cross-sensor one.
pub const RGB_SIGNALS: usize = 3;
/// Number of depth signals, after the RGB ones.
pub const DEPTH_SIGNALS: usize = 3;
/// Index of `cross_sensor` in [`SIGNALS`].
pub const CROSS_SIGNAL: usize = RGB_SIGNALS + DEPTH_SIGNALS;
/// Size of the appearance statistics: per-channel mean and std of the seg
/// encoder's conv1 (16 channels) and conv2 (32).
pub const APPEARANCE_DIM: usize = 2 * (16 + 32);
/// Probes of an RGB row: the seg decoder's mean per-pixel entropy, then the
/// appearance statistics.
pub const RGB_PROBES: usize = 1 + APPEARANCE_DIM;
/// Probes of a depth row: invalid fraction, far-plane fraction.
pub const DEPTH_PROBES: usize = 2;
/// Covariance shrinkage towards `tr(C)/d * I`.
pub const SHRINKAGE: f64 = 0.1;
/// Smallest standard deviation a raw signal is divided by.
pub const STD_FLOOR: f64 = 0.05;
/// Standardised signals are clamped to `[-CLIP, CLIP]`.
pub const CLIP: f64 = 10.0;

/// Mean and precision of one sensor's features over the clean training rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Gaussian {
    pub dim: usize,
    pub mean: Vec<f32>,
    /// Row-major `[dim, dim]` inverse of the regularised covariance.
    pub precision: Vec<f32>,
}

/// Inverse of the symmetric positive definite `a` (`[d, d]`, row-major)
/// through its Cholesky factor; `None` when `a` is not positive definite.
pub fn spd_inverse(a: &[f64], d: usize) -> Option<Vec<f64>> {
    // a = L L^T, L lower triangular.
    let mut l = vec![0f64; d * d];
    for i in 0..d {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i * d + k] * l[j * d + k]).sum();
            if i == j {
                let v = a[i * d + i] - s;
                if !(v > 0.0 && v.is_finite()) {
                    return None;
                }
                l[i * d + i] = v.sqrt();
            } else {
                l[i * d + j] = (a[i * d + j] - s) / l[j * d + j];
            }
        }
    }
    // inv(L) by forward substitution, then inv(a) = inv(L)^T inv(L).
    let mut li = vec![0f64; d * d];
    for c in 0..d {
        for i in c..d {
            let s: f64 = (c..i).map(|k| l[i * d + k] * li[k * d + c]).sum();
            let rhs = if i == c { 1.0 } else { 0.0 };
            li[i * d + c] = (rhs - s) / l[i * d + i];
        }
    }
    let mut inv = vec![0f64; d * d];
    for i in 0..d {
        for j in 0..=i {
            let s: f64 = (i.max(j)..d).map(|k| li[k * d + i] * li[k * d + j]).sum();
            inv[i * d + j] = s;
            inv[j * d + i] = s;
        }
    }
    Some(inv)
}

/// The mean of rows `rows` of `values` (`dim` columns), in f64, summed in
/// row order.
fn row_mean(values: &[f32], dim: usize, rows: &[usize]) -> Vec<f64> {
    let mut mean = vec![0f64; dim];
    for &i in rows {
        for (m, &x) in mean.iter_mut().zip(&values[i * dim..(i + 1) * dim]) {
            *m += f64::from(x);
        }
    }
    let n = rows.len() as f64;
    mean.iter_mut().for_each(|m| *m /= n);
    mean
}

/// Fits [`Gaussian`] to rows `rows` of `values` (`dim` columns).
pub fn fit_gaussian(values: &[f32], dim: usize, rows: &[usize]) -> Result<Gaussian> {
    if rows.is_empty() || dim == 0 {
        return Err(Error::Compute(
            "health: no rows to fit the feature distribution on".into(),
        ));
    }
    let n = rows.len() as f64;
    let mean = row_mean(values, dim, rows);
    let mut cov = vec![0f64; dim * dim];
    let mut centred = vec![0f64; dim];
    for &i in rows {
        for ((c, &x), m) in centred
            .iter_mut()
            .zip(&values[i * dim..(i + 1) * dim])
            .zip(&mean)
        {
            *c = f64::from(x) - m;
        }
        for a in 0..dim {
            for b in 0..=a {
                cov[a * dim + b] += centred[a] * centred[b];
            }
        }
    }
    for a in 0..dim {
        for b in 0..=a {
            let v = cov[a * dim + b] / n;
            cov[a * dim + b] = v;
            cov[b * dim + a] = v;
        }
    }
    let scale = (0..dim).map(|a| cov[a * dim + a]).sum::<f64>() / dim as f64;
    for a in 0..dim {
        for b in 0..dim {
            cov[a * dim + b] *= 1.0 - SHRINKAGE;
        }
        cov[a * dim + a] += SHRINKAGE * scale + 1e-6;
    }
    let precision = spd_inverse(&cov, dim).ok_or_else(|| {
        Error::Compute("health: the regularised covariance is not positive definite".into())
    })?;
    Ok(Gaussian {
        dim,
        mean: mean.iter().map(|&m| m as f32).collect(),
        precision: precision.iter().map(|&p| p as f32).collect(),
    })
}

impl Gaussian {
    /// Squared Mahalanobis distance of one feature vector (f64, for tests
    /// and statistics; the head computes the same in candle).
    pub fn distance_sq(&self, x: &[f32]) -> f64 {
        let d = self.dim;
        let c: Vec<f64> = x
            .iter()
            .zip(&self.mean)
            .map(|(&x, &m)| f64::from(x) - f64::from(m))
            .collect();
        let mut s = 0f64;
        for a in 0..d {
            let row: f64 = (0..d)
                .map(|b| f64::from(self.precision[a * d + b]) * c[b])
                .sum();
            s += c[a] * row;
        }
        s
    }
}

/// `ln(1 + D^2 / dim)`: the raw Mahalanobis signal.
pub fn log_distance(distance_sq: f64, dim: usize) -> f64 {
    (distance_sq.max(0.0) / dim.max(1) as f64).ln_1p()
}

/// Squared Mahalanobis distance per row in candle: `[B, d] -> [B, 1]`, with
/// `mean` `[d]` and `precision` `[d, d]`.
pub fn distance_sq_tensor(
    x: &Tensor,
    mean: &Tensor,
    precision: &Tensor,
) -> candle_core::Result<Tensor> {
    let c = x.broadcast_sub(mean)?; // [B, d]
    let pc = c.matmul(precision)?; // [B, d] (P symmetric)
    (pc * c)?.sum_keepdim(D::Minus1) // [B, 1]
}

/// Mean per-pixel entropy (nats) of the class softmax of `logits`
/// `[B, C, H, W]`: `[B]`.
pub fn mean_entropy(logits: &Tensor) -> Result<Vec<f32>> {
    let logp = candle_nn::ops::log_softmax(logits, 1)?; // [B, C, H, W]
    let h = (logp.exp()? * &logp)?.sum(1)?.neg()?; // [B, H, W]
    Ok(h.flatten_from(1)?.mean(1)?.to_vec1::<f32>()?) // [B]
}

/// Invalid (exactly 0) and far-plane (>= 1) fractions of one scaled depth
/// map (values in [0, 1]).
pub fn depth_probes(depth: &[f32]) -> [f32; 2] {
    let n = depth.len().max(1) as f32;
    let invalid = depth.iter().filter(|&&v| v <= 0.0).count() as f32 / n;
    let far = depth.iter().filter(|&&v| v >= 1.0).count() as f32 / n;
    [invalid, far]
}

/// Standardisation constants of the raw signals.
#[derive(Debug, Clone, PartialEq)]
pub struct SignalStats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// Mean and floored standard deviation of each raw signal column of `raw`
/// (`[m, N_SIGNALS]`, row-major).
pub fn signal_stats(raw: &[f64]) -> SignalStats {
    let m = (raw.len() / N_SIGNALS).max(1) as f64;
    let mut mean = [0f64; N_SIGNALS];
    for row in raw.chunks_exact(N_SIGNALS) {
        for (a, &v) in mean.iter_mut().zip(row) {
            *a += v;
        }
    }
    mean.iter_mut().for_each(|a| *a /= m);
    let mut var = [0f64; N_SIGNALS];
    for row in raw.chunks_exact(N_SIGNALS) {
        for ((a, &v), mu) in var.iter_mut().zip(row).zip(&mean) {
            *a += (v - mu).powi(2);
        }
    }
    SignalStats {
        mean: mean.iter().map(|&v| v as f32).collect(),
        std: var
            .iter()
            .map(|&v| (v / m).sqrt().max(STD_FLOOR) as f32)
            .collect(),
    }
}

/// The depth features predicted from the embedding, `B e + c`, and the
/// Gaussian of the residual `d - (B e + c)` (the `cross_sensor` signal).
#[derive(Debug, Clone, PartialEq)]
pub struct CrossFit {
    /// Row-major `[dd, de]`.
    pub weight: Vec<f32>,
    /// `[dd]`.
    pub bias: Vec<f32>,
    pub residual: Gaussian,
}

impl CrossFit {
    /// The residual `d - (B e + c)` of one pair, summed in f64.
    pub fn residual(&self, emb: &[f32], depth: &[f32]) -> Vec<f32> {
        let de = emb.len();
        depth
            .iter()
            .enumerate()
            .map(|(k, &d)| {
                let row = &self.weight[k * de..(k + 1) * de];
                let p: f64 = row
                    .iter()
                    .zip(emb)
                    .map(|(&w, &e)| f64::from(w) * f64::from(e))
                    .sum::<f64>()
                    + f64::from(self.bias[k]);
                (f64::from(d) - p) as f32
            })
            .collect()
    }
}

/// Fits [`CrossFit`] on `rows`: `B = C_de P_e` with `P_e` the embedding's
/// fitted precision, `c = mu_d - B mu_e`, then the residuals' Gaussian.
pub fn fit_cross(
    emb: &[f32],
    de: usize,
    depth: &[f32],
    dd: usize,
    emb_g: &Gaussian,
    rows: &[usize],
) -> Result<CrossFit> {
    if rows.is_empty() {
        return Err(Error::Compute(
            "health: no rows to fit the cross-sensor residual on".into(),
        ));
    }
    let n = rows.len() as f64;
    let mu_d = row_mean(depth, dd, rows);
    let mu_e: Vec<f64> = emb_g.mean.iter().map(|&m| f64::from(m)).collect();
    // C_de [dd, de].
    let mut c_de = vec![0f64; dd * de];
    for &i in rows {
        let e = &emb[i * de..(i + 1) * de];
        for (k, &d) in depth[i * dd..(i + 1) * dd].iter().enumerate() {
            let dk = f64::from(d) - mu_d[k];
            for (c, (&x, m)) in c_de[k * de..(k + 1) * de]
                .iter_mut()
                .zip(e.iter().zip(&mu_e))
            {
                *c += dk * (f64::from(x) - m);
            }
        }
    }
    c_de.iter_mut().for_each(|c| *c /= n);
    // B = C_de P_e (P_e symmetric).
    let mut weight = vec![0f64; dd * de];
    for k in 0..dd {
        for j in 0..de {
            weight[k * de + j] = (0..de)
                .map(|a| c_de[k * de + a] * f64::from(emb_g.precision[a * de + j]))
                .sum();
        }
    }
    let bias: Vec<f64> = (0..dd)
        .map(|k| mu_d[k] - (0..de).map(|j| weight[k * de + j] * mu_e[j]).sum::<f64>())
        .collect();
    let mut cross = CrossFit {
        weight: weight.iter().map(|&w| w as f32).collect(),
        bias: bias.iter().map(|&b| b as f32).collect(),
        residual: Gaussian {
            dim: dd,
            mean: vec![0.0; dd],
            precision: vec![0.0; dd * dd],
        },
    };
    let mut residuals = vec![0f32; depth.len()];
    for &i in rows {
        let r = cross.residual(&emb[i * de..(i + 1) * de], &depth[i * dd..(i + 1) * dd]);
        residuals[i * dd..(i + 1) * dd].copy_from_slice(&r);
    }
    cross.residual = fit_gaussian(&residuals, dd, rows)?;
    Ok(cross)
}

/// Everything a health head stores: the feature distributions of both
/// sensors, of the RGB appearance statistics and of the cross-sensor
/// residual, and the signals' standardisation.
#[derive(Debug, Clone, PartialEq)]
pub struct HealthFit {
    pub embedding: Gaussian,
    pub appearance: Gaussian,
    pub depth: Gaussian,
    pub cross: CrossFit,
    pub signals: SignalStats,
}

/// Fits [`HealthFit`] on the clean rows `rows`: features `emb` `[n, de]`,
/// `depth` `[n, dd]`, probes `rgb_probes` `[n, RGB_PROBES]` (entropy, then
/// the appearance statistics), `depth_probes` `[n, 2]`.
pub fn fit(
    emb: &[f32],
    de: usize,
    depth: &[f32],
    dd: usize,
    rgb_probes: &[f32],
    depth_probes: &[f32],
    rows: &[usize],
) -> Result<HealthFit> {
    let embedding = fit_gaussian(emb, de, rows)?;
    let depth_g = fit_gaussian(depth, dd, rows)?;
    let stats: Vec<f32> = rgb_probes
        .chunks_exact(RGB_PROBES)
        .flat_map(|q| q[1..].iter().copied())
        .collect();
    let appearance = fit_gaussian(&stats, APPEARANCE_DIM, rows)?;
    let cross = fit_cross(emb, de, depth, dd, &embedding, rows)?;
    let mut fit = HealthFit {
        embedding,
        appearance,
        depth: depth_g,
        cross,
        signals: SignalStats {
            mean: vec![0.0; N_SIGNALS],
            std: vec![1.0; N_SIGNALS],
        },
    };
    let mut raw = Vec::with_capacity(rows.len() * N_SIGNALS);
    for &i in rows {
        raw.extend(fit.raw_signals(
            &emb[i * de..(i + 1) * de],
            &depth[i * dd..(i + 1) * dd],
            &rgb_probes[i * RGB_PROBES..(i + 1) * RGB_PROBES],
            &depth_probes[i * DEPTH_PROBES..(i + 1) * DEPTH_PROBES],
        ));
    }
    fit.signals = signal_stats(&raw);
    Ok(fit)
}

impl HealthFit {
    /// The raw (unstandardised) signals of one (depth row, RGB row) pair,
    /// in f64: what the head computes in candle.
    pub fn raw_signals(
        &self,
        emb: &[f32],
        depth: &[f32],
        rgb_probes: &[f32],
        depth_probes: &[f32],
    ) -> [f64; N_SIGNALS] {
        let r = self.cross.residual(emb, depth);
        [
            log_distance(self.embedding.distance_sq(emb), self.embedding.dim),
            f64::from(rgb_probes[0]),
            log_distance(
                self.appearance.distance_sq(&rgb_probes[1..]),
                self.appearance.dim,
            ),
            log_distance(self.depth.distance_sq(depth), self.depth.dim),
            f64::from(depth_probes[0]),
            f64::from(depth_probes[1]),
            log_distance(self.cross.residual.distance_sq(&r), self.cross.residual.dim),
        ]
    }
}

/// A health gate's constants (docs/models.md, "The health gate"): per
/// sensor the threshold on its gate score, the median of that score on the
/// clean training rows (the scale of [`normalised_margin`]), the blank
/// input that replaces a gated one and that blank input's own score; and
/// the clean training rows' mean steer, the prior a frame with no sensor to
/// trust steers.
#[derive(Debug, Clone, PartialEq)]
pub struct GateFit {
    pub depth_threshold: f32,
    pub rgb_threshold: f32,
    pub depth_median: f32,
    pub rgb_median: f32,
    pub depth_blank_score: f32,
    pub rgb_blank_score: f32,
    pub prior_steer: f32,
    pub blank_depth: Vec<f32>,
    pub blank_depth_probes: Vec<f32>,
    pub blank_embedding: Vec<f32>,
    pub blank_rgb_probes: Vec<f32>,
}

/// The threshold that at most a fraction `false_alarm` of `scores` exceed:
/// the smallest score with at least `(1 - false_alarm)` of them at or below
/// it. NaN scores count as exceeding any threshold.
pub fn gate_threshold(scores: &[f32], false_alarm: f64) -> f32 {
    let mut s: Vec<f32> = scores.iter().copied().filter(|v| !v.is_nan()).collect();
    if s.is_empty() {
        return f32::MAX;
    }
    s.sort_by(f32::total_cmp);
    let m = scores.len() as f64;
    // Rows allowed above the threshold, NaNs included.
    let allowed = (false_alarm * m).floor() as usize;
    let above_nan = allowed.saturating_sub(scores.len() - s.len());
    let k = s.len().saturating_sub(above_nan + 1);
    s[k]
}

/// The median of the finite `scores` (the mean of the two middle ones for
/// an even count); 0 when there are none.
pub fn median(scores: &[f32]) -> f32 {
    let mut s: Vec<f32> = scores.iter().copied().filter(|v| v.is_finite()).collect();
    if s.is_empty() {
        return 0.0;
    }
    s.sort_by(f32::total_cmp);
    let m = s.len() / 2;
    if s.len() % 2 == 1 {
        s[m]
    } else {
        (s[m - 1] + s[m]) / 2.0
    }
}

/// Smallest `threshold - median` a margin is divided by.
pub const SPREAD_FLOOR: f32 = 1e-3;

/// How far out a gate score is relative to its sensor's own clean training
/// distribution: `(score - threshold) / (threshold - median)`, 0 at the
/// threshold, 1 when the score lies as far above the threshold as the
/// threshold lies above the clean median. The double-failure rule compares
/// it across sensors, whose scores have different spreads.
pub fn normalised_margin(score: f32, threshold: f32, median: f32) -> f32 {
    (score - threshold) / (threshold - median).max(SPREAD_FLOOR)
}

/// The double-failure rule: with both sensors gated, RGB is trusted (the
/// head runs on it with depth blanked) when its normalised margin is the
/// smaller; otherwise, ties included, the depth net steers.
pub fn trust_rgb_in_double_failure(depth_margin: f32, rgb_margin: f32) -> bool {
    rgb_margin < depth_margin
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_gate_threshold_lets_through_the_budget_and_no_more() {
        let scores: Vec<f32> = (0..1000).map(|i| i as f32).collect();
        let t = gate_threshold(&scores, 0.005);
        assert_eq!(scores.iter().filter(|&&s| s > t).count(), 5);
        assert_eq!(gate_threshold(&scores, 0.0), 999.0);
        // Ties at the threshold are not gated: never more than the budget.
        let tied = vec![1.0f32; 100];
        assert_eq!(gate_threshold(&tied, 0.1), 1.0);
        let mut with_nan = scores.clone();
        with_nan[0] = f32::NAN;
        let t = gate_threshold(&with_nan, 0.005);
        assert_eq!(with_nan.iter().filter(|&&s| s.is_nan() || s > t).count(), 5);
    }

    use super::*;

    #[test]
    fn spd_inverse_inverts_and_refuses_an_indefinite_matrix() {
        let a = [4.0, 2.0, 0.6, 2.0, 2.0, 0.5, 0.6, 0.5, 3.0];
        let inv = spd_inverse(&a, 3).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                let p: f64 = (0..3).map(|k| a[i * 3 + k] * inv[k * 3 + j]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((p - want).abs() < 1e-12, "{i} {j} {p}");
            }
        }
        assert!(spd_inverse(&[1.0, 2.0, 2.0, 1.0], 2).is_none());
    }

    #[test]
    fn mahalanobis_of_an_isotropic_sample_is_its_scaled_distance() {
        // Four points at (+-1, +-1): mean 0, covariance I, shrinkage keeps I.
        let v = [1.0, 1.0, -1.0, 1.0, 1.0, -1.0, -1.0, -1.0];
        let g = fit_gaussian(&v, 2, &[0, 1, 2, 3]).unwrap();
        assert_eq!(g.mean, vec![0.0, 0.0]);
        let d = g.distance_sq(&[3.0, 0.0]);
        assert!((d - 9.0 / (1.0 + 1e-6)).abs() < 1e-4, "{d}");
        // A constant column: finite precision thanks to the shrinkage.
        let c = [1.0, 5.0, 2.0, 5.0, 3.0, 5.0];
        let g = fit_gaussian(&c, 2, &[0, 1, 2]).unwrap();
        assert!(g.precision.iter().all(|p| p.is_finite()));
        assert!(g.distance_sq(&[2.0, 6.0]) > g.distance_sq(&[2.0, 5.0]));
    }

    #[test]
    fn the_tensor_distance_matches_the_scalar_one() {
        let v: Vec<f32> = (0..40).map(|i| ((i * 7919) % 13) as f32 * 0.3).collect();
        let g = fit_gaussian(&v, 4, &(0..10).collect::<Vec<_>>()).unwrap();
        let dev = candle_core::Device::Cpu;
        let x = Tensor::from_slice(&v[..8], (2, 4), &dev).unwrap();
        let m = Tensor::from_slice(&g.mean, 4, &dev).unwrap();
        let p = Tensor::from_slice(&g.precision, (4, 4), &dev).unwrap();
        let got = distance_sq_tensor(&x, &m, &p)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        for (r, row) in got.iter().enumerate() {
            let want = g.distance_sq(&v[r * 4..(r + 1) * 4]);
            assert!((f64::from(row[0]) - want).abs() < 1e-3 * want.max(1.0));
        }
    }

    #[test]
    fn entropy_is_zero_for_a_certain_pixel_and_ln_c_for_a_uniform_one() {
        let dev = candle_core::Device::Cpu;
        // [1, 2, 1, 2]: pixel 0 certain (class 0 far ahead), pixel 1 uniform.
        let logits = Tensor::from_slice(&[100f32, 0.0, 0.0, 0.0], (1, 2, 1, 2), &dev).unwrap();
        let h = mean_entropy(&logits).unwrap();
        assert!((h[0] - 2f32.ln() / 2.0).abs() < 1e-5, "{h:?}");
    }

    #[test]
    fn the_double_failure_rule_trusts_the_less_anomalous_sensor() {
        // Depth: threshold 3, clean median 1 (spread 2); RGB: 5 and 4 (spread 1).
        let depth = normalised_margin(7.0, 3.0, 1.0); // (7 - 3) / 2
        let rgb = normalised_margin(6.0, 5.0, 4.0); // (6 - 5) / 1
        assert_eq!((depth, rgb), (2.0, 1.0));
        assert!(trust_rgb_in_double_failure(depth, rgb));
        // Raw margins would say the opposite (4 against 1): the scale matters.
        let rgb = normalised_margin(8.0, 5.0, 4.0); // 3
        assert!(!trust_rgb_in_double_failure(depth, rgb));
        // A tie goes to the depth net.
        assert!(!trust_rgb_in_double_failure(2.0, 2.0));
        // A threshold at the median is divided by the floor, not by 0.
        assert_eq!(normalised_margin(1.0, 1.0, 1.0), 0.0);
        assert!(normalised_margin(1.5, 1.0, 1.0).is_finite());
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0, f32::NAN]), 2.5);
    }

    #[test]
    fn depth_probes_count_zeros_and_the_far_plane() {
        assert_eq!(depth_probes(&[0.0, 0.5, 1.0, 1.0]), [0.25, 0.5]);
    }

    #[test]
    fn signal_stats_floor_the_std_of_a_constant_signal() {
        let raw: Vec<f64> = (0..4)
            .flat_map(|i| [i as f64, 1.0, 0.5, 2.0, 0.0, 0.3, 0.7])
            .collect();
        let s = signal_stats(&raw);
        assert_eq!(s.mean[0], 1.5);
        assert!((s.std[0] - 1.25f32.sqrt()).abs() < 1e-6);
        assert_eq!(s.std[4], STD_FLOOR as f32);
    }
}
