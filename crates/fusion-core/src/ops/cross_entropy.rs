//! Per-pixel softmax cross-entropy over `[B, C, H, W]` logits in one pass, as a
//! candle `CustomOp1` for f32 on the CPU (no permute to `[N, C]`, no
//! `log_softmax` tensor, no gather).
//!
//! `loss = sum_i w[t_i] (lse_i - z_i[t_i]) / sum_i w[t_i]` over the `N = B H W`
//! pixels `i`, with `lse_i = log sum_c exp z_i[c]` and `w = 1` without class
//! weights (then the plain mean), as PyTorch's
//! `F.cross_entropy(logits, targets, weight=w)`.
//!
//! Gradient: `dz_i[c] = g w[t_i] / sum_j w[t_j] (softmax_i[c] - [c == t_i])`
//! with `g` the loss's upstream gradient. When the logits are part of a graph,
//! the forward pass computes it for `g = 1` alongside the loss (each `exp`
//! once) and keeps it for `bwd`, which hands it over (scaled if `g != 1`);
//! otherwise `bwd` makes it in a pass of its own. Both directions walk a
//! sample's pixels in blocks, channel-outer (channel planes are contiguous),
//! with per-pixel max and sum vectors for the block; samples are cut into
//! fixed groups the threads take ([`super::cpu::par_ranges`]), partial sums
//! added in group order.
//!
//! [`crate::train::pixel_cross_entropy`] validates the arguments and picks this
//! op or the stock candle ops.

use candle_core::{bail, CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

use std::sync::Mutex;

use super::cpu::{f32_slice, par_ranges, par_zeroed};
use super::simd::vector_fn;

const NAME: &str = "fusion-pixel-cross-entropy";

/// Pixels per block: 8 channels x 512 pixels x 4 bytes = 16 KiB stays in L1/L2.
const BLOCK: usize = 512;

/// The op over the logits; targets and weights are constants of the op.
#[derive(Debug)]
pub struct PixelCrossEntropy {
    /// `[B * H * W]` class ids, each `< C` (checked by the caller).
    targets: Vec<u32>,
    /// `[C]` class weights, or none (all 1).
    weights: Option<Vec<f32>>,
    /// Compute the gradient in the forward pass (the logits are in a graph).
    with_grad: bool,
    /// That gradient for an upstream gradient of 1, until `bwd` takes it.
    grad: Mutex<Option<Vec<f32>>>,
}

impl PixelCrossEntropy {
    /// `targets`: `B H W` ids `< C`; `weights`: `C` values or none;
    /// `with_grad`: also compute the gradient during the forward pass (when
    /// a backward will follow), so that the backward needs no pass of its own.
    pub fn new(targets: Vec<u32>, weights: Option<Vec<f32>>, with_grad: bool) -> Self {
        Self {
            targets,
            weights,
            with_grad,
            grad: Mutex::new(None),
        }
    }

    fn dims(&self, l: &Layout) -> Result<(usize, usize, usize)> {
        let (b, c, h, w) = l.shape().dims4()?;
        let n = h * w;
        if self.targets.len() != b * n {
            bail!(
                "{NAME}: {} targets for logits {:?}",
                self.targets.len(),
                l.shape().dims()
            )
        }
        if let Some(wt) = &self.weights {
            if wt.len() != c {
                bail!("{NAME}: {} class weights for {c} classes", wt.len())
            }
        }
        if let Some(&t) = self.targets.iter().max() {
            if t as usize >= c {
                bail!("{NAME}: class id {t} out of range for {c} classes")
            }
        }
        Ok((b, c, n))
    }

    /// `sum_i w[t_i]` over every pixel.
    fn weight_sum(&self) -> f64 {
        weight_sum(&self.targets, self.weights.as_deref())
    }
}

/// `sum_i w[t_i]` over the pixels' class ids (their count without weights):
/// the loss's denominator.
pub fn weight_sum(targets: &[u32], weights: Option<&[f32]>) -> f64 {
    match weights {
        None => targets.len() as f64,
        Some(w) => targets.iter().map(|&t| f64::from(w[t as usize])).sum(),
    }
}

/// `exp(x)` for `x <= 0` (the kernel only takes it of `z - max`), branch-free
/// so that the loops calling it vectorise: Cephes' `expf` (range reduction by
/// `ln 2` in two parts, degree-5 polynomial), relative error below 2e-7 for
/// `x >= -87`; below that it returns about `exp(-87)` instead of a subnormal
/// or 0, which is below every tolerance that matters here (a softmax term
/// `< 2e-38`).
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding it rounds to an integer, kept in the low mantissa bits.
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 0.0);
    let m = x * LOG2E + MAGIC;
    let n = m - MAGIC; // round(x / ln 2), as a float
    let ni = m.to_bits() as i32 - MAGIC.to_bits() as i32; // the same, as an integer
    let r = x - n * C1 - n * C2;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    e * f32::from_bits(((ni + 127) << 23) as u32)
}

/// Per-pixel max `m` and `s = sum_c exp(z_c - m)` of one block: `z` is the
/// sample's `[C, n]` logits, the block is pixels `p0..p0 + m.len()`.
#[inline(always)]
fn block_max_sum(z: &[f32], c: usize, n: usize, p0: usize, m: &mut [f32], s: &mut [f32]) {
    let len = m.len();
    m.copy_from_slice(&z[p0..p0 + len]);
    for k in 1..c {
        let row = &z[k * n + p0..k * n + p0 + len];
        for (mv, &v) in m.iter_mut().zip(row) {
            *mv = mv.max(v);
        }
    }
    s.fill(0.0);
    for k in 0..c {
        let row = &z[k * n + p0..k * n + p0 + len];
        for ((sv, &v), &mv) in s.iter_mut().zip(row).zip(m.iter()) {
            *sv += exp_nonpositive(v - mv);
        }
    }
}

/// Weighted NLL sum over the samples `range`; with `grad` (that range's part
/// of `dz`, `[len, C, n]`) also `dz = scale w[t] (softmax - onehot)`.
fn ce_kernel(
    ce: &PixelCrossEntropy,
    z: &[f32],
    (c, n): (usize, usize),
    range: std::ops::Range<usize>,
    mut grad: Option<&mut [f32]>,
    scale: f32,
) -> f64 {
    let per = c * n;
    let weights = ce.weights.as_deref();
    let mut total = 0f64;
    for (j, i) in range.enumerate() {
        let zb = &z[i * per..(i + 1) * per];
        let tb = &ce.targets[i * n..(i + 1) * n];
        let db = grad.as_deref_mut().map(|g| &mut g[j * per..(j + 1) * per]);
        total += ce_sample(zb, tb, weights, c, db, scale);
    }
    total
}

vector_fn! {
    /// Weighted NLL sum of one sample's pixels: `zb` its `[C, n]` logits, `tb`
    /// its `n` class ids, `weights` the class weights (or all 1). With `db`
    /// (`[C, n]`) also `db = scale w[t] (softmax - onehot)` in the same pass,
    /// each `exp` taken once.
    pub fn ce_sample(
        zb: &[f32],
        tb: &[u32],
        weights: Option<&[f32]>,
        c: usize,
        db: Option<&mut [f32]>,
        scale: f32,
    ) -> f64 {
        let n = tb.len();
        let weight = |t: u32| weights.map_or(1.0, |w| w[t as usize]);
        let mut db = db;
        let mut total = 0f64;
        let (mut m, mut sm, mut coef) = ([0f32; BLOCK], [0f32; BLOCK], [0f32; BLOCK]);
        for p0 in (0..n).step_by(BLOCK) {
            let len = BLOCK.min(n - p0);
            let (m, sm, coef) = (&mut m[..len], &mut sm[..len], &mut coef[..len]);
            let tq = &tb[p0..p0 + len];
            match db.as_deref_mut() {
                None => block_max_sum(zb, c, n, p0, m, sm),
                Some(db) => {
                    // exp(z - m) straight into dz, summed on the way.
                    m.copy_from_slice(&zb[p0..p0 + len]);
                    for k in 1..c {
                        for (mv, &v) in m.iter_mut().zip(&zb[k * n + p0..k * n + p0 + len]) {
                            *mv = mv.max(v);
                        }
                    }
                    sm.fill(0.0);
                    for k in 0..c {
                        let r = k * n + p0..k * n + p0 + len;
                        let (row, out) = (&zb[r.clone()], &mut db[r]);
                        for (((o, &v), &mv), sv) in
                            out.iter_mut().zip(row).zip(m.iter()).zip(sm.iter_mut())
                        {
                            *o = exp_nonpositive(v - mv);
                            *sv += *o;
                        }
                    }
                }
            }
            let mut acc = 0f32;
            for (q, ((&mv, &sv), &t)) in m.iter().zip(sm.iter()).zip(tq).enumerate() {
                let nll = mv + sv.ln() - zb[t as usize * n + p0 + q];
                acc += weight(t) * nll;
            }
            total += acc as f64;
            let Some(db) = db.as_deref_mut() else {
                continue;
            };
            // softmax * scale * w[t] = exp(z - m) * coef
            for ((cv, &sv), &t) in coef.iter_mut().zip(sm.iter()).zip(tq) {
                *cv = scale * weight(t) / sv;
            }
            for k in 0..c {
                let out = &mut db[k * n + p0..k * n + p0 + len];
                for (o, &cv) in out.iter_mut().zip(coef.iter()) {
                    *o *= cv;
                }
            }
            // - scale * w[t] at the target class
            for (q, &t) in tq.iter().enumerate() {
                db[t as usize * n + p0 + q] -= scale * weight(t);
            }
        }
        total
    }
}

impl CustomOp1 for PixelCrossEntropy {
    fn name(&self) -> &'static str {
        NAME
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, n) = self.dims(l)?;
        let z = f32_slice(s, l, NAME, "logits")?;
        let weight_sum = self.weight_sum();
        let partials = if self.with_grad {
            // The gradient for an upstream 1 (`loss.backward()`), kept for `bwd`.
            let scale = (1.0 / weight_sum) as f32;
            let (dz, partials) = par_zeroed(b, c * n, 0, |range, part| {
                ce_kernel(self, z, (c, n), range, Some(part), scale)
            });
            if let Ok(mut cache) = self.grad.lock() {
                *cache = Some(dz);
            }
            partials
        } else {
            par_ranges(b, |range| ce_kernel(self, z, (c, n), range, None, 0.0))
        };
        let loss = partials.iter().sum::<f64>() / weight_sum;
        Ok((CpuStorage::F32(vec![loss as f32]), Shape::from(())))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let g = grad_res
            .to_dtype(candle_core::DType::F32)?
            .to_scalar::<f32>()?;
        let cached = self.grad.lock().ok().and_then(|mut c| c.take());
        if let Some(dz) = cached {
            let dz = Tensor::from_vec(dz, arg.shape(), arg.device())?;
            return Ok(Some(if g == 1.0 { dz } else { (dz * g as f64)? }));
        }
        let back = PixelCrossEntropyBackward {
            op: self,
            scale: (g as f64 / self.weight_sum()) as f32,
        };
        Ok(Some(arg.apply_op1_no_bwd(&back)?))
    }
}

/// `logits -> dloss/dlogits`, given the upstream gradient folded into `scale`
/// (when the forward kept no gradient, e.g. a second backward).
struct PixelCrossEntropyBackward<'a> {
    op: &'a PixelCrossEntropy,
    /// `g / sum_i w[t_i]`.
    scale: f32,
}

impl CustomOp1 for PixelCrossEntropyBackward<'_> {
    fn name(&self) -> &'static str {
        "fusion-pixel-cross-entropy-backward"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, n) = self.op.dims(l)?;
        let z = f32_slice(s, l, NAME, "logits")?;
        let (dz, _) = par_zeroed(b, c * n, 0, |range, part| {
            ce_kernel(self.op, z, (c, n), range, Some(part), self.scale)
        });
        Ok((CpuStorage::F32(dz), l.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_nonpositive_matches_std_exp() {
        let mut worst = 0f64;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let (got, want) = (exp_nonpositive(x) as f64, (x as f64).exp());
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 2e-7, "worst relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(-1e4) < 2e-38);
        assert!(exp_nonpositive(f32::NEG_INFINITY) < 2e-38);
    }
}
