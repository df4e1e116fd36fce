//! The fused training step of the conditional fusion heads (`conditional`,
//! `health-conditional`, with or without the certainty net and the health
//! gate's depth-net fallback): forward, Huber loss (+ Laplace NLL) and every
//! trained weight's gradient in plain loops over a batch's slices.
//!
//! Why: a head is ~2k weights and a batch is 32 rows, so candle's autograd
//! step (some 60 tensor ops forward, twice that backward, each allocating)
//! costs far more in dispatch than in arithmetic. The loops compute the same
//! function as `models::fusion` (the candle path stays the reference: tests
//! compare both to ~1e-5), but sum in another order, so the bits differ.
//!
//! Layout: row-major `[B, n]` activations, `[out, in]` weights (candle's
//! `Linear`). Gradient conventions follow candle's backward: ReLU passes the
//! gradient where its input is >= 0; a clamp passes it strictly inside its
//! bounds and halves it exactly at a bound (candle's `maximum`/`minimum`).

use super::simd::vector_fn;

/// A linear layer's parameters: `w` `[out, inp]`, `b` `[out]`.
#[derive(Debug, Clone, Copy)]
pub struct Dense<'a> {
    pub w: &'a [f32],
    pub b: &'a [f32],
    pub inp: usize,
    pub out: usize,
}

/// A linear layer's gradients.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseGrad {
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

/// The trained layers of a conditional head.
#[derive(Debug, Clone, Copy)]
pub struct StepWeights<'a> {
    /// Conditional net: `[F (+ h)] -> H -> ReLU -> S -> tanh?`.
    pub cond1: Dense<'a>,
    pub cond2: Dense<'a>,
    /// `C = tanh(..)` (`false`: linear C).
    pub tanh: bool,
    /// Control on `[F, C]`: `-> K -> ReLU -> 1`.
    pub control1: Dense<'a>,
    pub control2: Dense<'a>,
    /// Certainty net on `[F, C (, h)]`, detached: `-> K -> ReLU -> 1`.
    pub certainty: Option<(Dense<'a>, Dense<'a>)>,
    /// Bounds of the predicted `log b`.
    pub log_scale_range: (f32, f32),
}

/// One batch's constant inputs (nothing upstream of them is trained).
#[derive(Debug, Clone, Copy)]
pub struct StepInputs<'a> {
    pub rows: usize,
    /// `[B, nf]` standardised `concat(d, e)` (after the gate).
    pub features: &'a [f32],
    /// `[B, nh]` clamped health signals (health head), beside F in the
    /// conditional net's and the certainty net's inputs.
    pub health: Option<&'a [f32]>,
    /// Rows steered by the depth-net fallback (1) and its steer `[B]`.
    pub fallback: Option<(&'a [u8], &'a [f32])>,
    /// `[B]` steering targets.
    pub target: &'a [f32],
}

/// The step's result.
#[derive(Debug, Clone, PartialEq)]
pub struct StepGrads {
    /// Huber loss plus (with certainty) the Laplace NLL, batch means.
    pub loss: f32,
    /// The Huber loss alone and the NLL (with certainty).
    pub huber: f32,
    pub nll: Option<f32>,
    /// Whether the gradients below were computed (empty otherwise).
    pub with_grads: bool,
    pub cond1: DenseGrad,
    pub cond2: DenseGrad,
    pub control1: DenseGrad,
    pub control2: DenseGrad,
    pub certainty: Option<(DenseGrad, DenseGrad)>,
}

/// `y [n, out] = x [n, inp] W^T + b`.
fn forward(x: &[f32], n: usize, d: &Dense) -> Vec<f32> {
    let mut y = vec![0f32; n * d.out];
    forward_into(x, d.w, d.b, d.inp, &mut y);
    y
}

/// Rows of [`forward`] computed side by side, one per vector lane.
const ROW_LANES: usize = 8;

vector_fn! {
    /// [`forward`]'s product into `y` `[n, out]` (`out = b.len()`). Each
    /// output is the sequential sum `((-0 + x_0 w_0) + x_1 w_1) + ...` then
    /// `+ b`, as `Iterator::sum` adds (from -0.0, no fused multiply-add), so
    /// every CPU and every copy gives the same bits. A dot product is a chain
    /// of dependent adds, so instead of one row at a time `ROW_LANES` rows
    /// run in the lanes of a vector (their inputs transposed first), each
    /// lane keeping that order; the last rows go one at a time.
    fn forward_into(x: &[f32], w: &[f32], b: &[f32], inp: usize, y: &mut [f32]) {
        let out = b.len();
        let n = y.len() / out;
        let blocks = n / ROW_LANES;
        let mut xt = vec![0f32; inp * ROW_LANES];
        for blk in 0..blocks {
            let r0 = blk * ROW_LANES;
            for (l, xr) in x[r0 * inp..(r0 + ROW_LANES) * inp]
                .chunks_exact(inp)
                .enumerate()
            {
                for (k, &v) in xr.iter().enumerate() {
                    xt[k * ROW_LANES + l] = v;
                }
            }
            for (o, (wo, &bo)) in w.chunks_exact(inp).zip(b).enumerate() {
                let mut acc = [-0.0f32; ROW_LANES];
                for (xk, &wk) in xt.chunks_exact(ROW_LANES).zip(wo) {
                    for (a, &v) in acc.iter_mut().zip(xk) {
                        *a += v * wk;
                    }
                }
                for (l, a) in acc.iter().enumerate() {
                    y[(r0 + l) * out + o] = a + bo;
                }
            }
        }
        let r0 = blocks * ROW_LANES;
        for (xi, yi) in x[r0 * inp..n * inp]
            .chunks_exact(inp)
            .zip(y[r0 * out..].chunks_exact_mut(out))
        {
            for ((yo, wo), bo) in yi.iter_mut().zip(w.chunks_exact(inp)).zip(b) {
                let s: f32 = xi.iter().zip(wo).map(|(a, b)| a * b).sum();
                *yo = s + bo;
            }
        }
    }
}

/// Accumulates the weight and bias gradients of `y = x W^T + b` from `g`
/// `[n, out]`; returns `dx` `[n, inp]` when `want_dx`.
fn backward(x: &[f32], d: &Dense, g: &[f32], want_dx: bool) -> (DenseGrad, Option<Vec<f32>>) {
    let mut gw = vec![0f32; d.out * d.inp];
    let mut gb = vec![0f32; d.out];
    let n = g.len() / d.out;
    weight_grads(x, g, d.inp, &mut gw, &mut gb);
    let dx = want_dx.then(|| {
        let mut dx = vec![0f32; n * d.inp];
        input_grads(g, d.w, d.inp, &mut dx);
        dx
    });
    (DenseGrad { w: gw, b: gb }, dx)
}

vector_fn! {
    /// `gw += g^T x`, `gb += sum of g`, row after row (the loops over `k`
    /// are independent lanes: the same bits in every copy).
    fn weight_grads(x: &[f32], g: &[f32], inp: usize, gw: &mut [f32], gb: &mut [f32]) {
        let out = gb.len();
        for (xi, gi) in x.chunks_exact(inp).zip(g.chunks_exact(out)) {
            for ((gwo, gbo), &go) in gw.chunks_exact_mut(inp).zip(gb.iter_mut()).zip(gi) {
                *gbo += go;
                for (w, &xk) in gwo.iter_mut().zip(xi) {
                    *w += go * xk;
                }
            }
        }
    }
}

vector_fn! {
    /// `dx += g w`, output after output per row.
    fn input_grads(g: &[f32], w: &[f32], inp: usize, dx: &mut [f32]) {
        let out = w.len() / inp;
        for (dxi, gi) in dx.chunks_exact_mut(inp).zip(g.chunks_exact(out)) {
            for (wo, &go) in w.chunks_exact(inp).zip(gi) {
                for (v, &wk) in dxi.iter_mut().zip(wo) {
                    *v += go * wk;
                }
            }
        }
    }
}

fn relu(v: &mut [f32]) {
    for x in v {
        *x = x.max(0.0);
    }
}

/// `g` where the pre-activation `a` is >= 0 (candle's ReLU backward).
fn relu_backward(g: &mut [f32], a: &[f32]) {
    for (g, &a) in g.iter_mut().zip(a) {
        // `a >= 0` is false for NaN too.
        if a < 0.0 || a.is_nan() {
            *g = 0.0;
        }
    }
}

/// Row-wise `[a_i | b_i]` of `a` `[n, na]` and `b` `[n, nb]`.
fn concat(a: &[f32], na: usize, b: &[f32], nb: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(a.len() + b.len());
    for (ai, bi) in a.chunks_exact(na).zip(b.chunks_exact(nb)) {
        out.extend_from_slice(ai);
        out.extend_from_slice(bi);
    }
    out
}

/// One training step's loss and gradients (see the module docs); with
/// `with_grads = false` the losses alone (validation).
pub fn step(w: &StepWeights, x: &StepInputs, with_grads: bool) -> StepGrads {
    let n = x.rows;
    let nf = x.features.len() / n.max(1);
    let nh = x.health.map_or(0, |h| h.len() / n.max(1));
    let s = w.cond2.out;
    // Forward.
    let u = match x.health {
        Some(h) => concat(x.features, nf, h, nh),
        None => x.features.to_vec(),
    };
    let a1 = forward(&u, n, &w.cond1);
    let mut r1 = a1.clone();
    relu(&mut r1);
    let mut c = forward(&r1, n, &w.cond2);
    if w.tanh {
        for v in &mut c {
            *v = v.tanh();
        }
    }
    let xc = concat(x.features, nf, &c, s);
    let a3 = forward(&xc, n, &w.control1);
    let mut r3 = a3.clone();
    relu(&mut r3);
    let head_steer = forward(&r3, n, &w.control2);
    let mut steer = head_steer;
    if let Some((mask, fb)) = x.fallback {
        for ((v, &m), &f) in steer.iter_mut().zip(mask).zip(fb) {
            if m != 0 {
                *v = f;
            }
        }
    }
    // Huber (delta 1), mean; its gradient is the clamped residual.
    let inv_n = 1.0 / n as f32;
    let mut huber = 0f32;
    let mut g_steer = vec![0f32; n];
    for (i, ((g, &sv), &y)) in g_steer.iter_mut().zip(&steer).zip(x.target).enumerate() {
        let d = sv - y;
        let ad = d.abs();
        huber += if ad <= 1.0 { d * d * 0.5 } else { ad - 0.5 };
        let fell_back = x.fallback.is_some_and(|(m, _)| m[i] != 0);
        if !fell_back {
            *g = d.clamp(-1.0, 1.0) * inv_n;
        }
    }
    let huber = huber * inv_n;
    let mut nll_mean = None;
    // Certainty: Laplace NLL on the detached steer and input.
    let certainty = w.certainty.as_ref().and_then(|(q1, q2)| {
        let z = match x.health {
            Some(h) => concat(&xc, nf + s, h, nh),
            None => xc.clone(),
        };
        let a5 = forward(&z, n, q1);
        let mut r5 = a5.clone();
        relu(&mut r5);
        let ls = forward(&r5, n, q2);
        let (lo, hi) = w.log_scale_range;
        let mut nll = 0f32;
        let mut g_ls = vec![0f32; n];
        for (((g, &l), &y), &sv) in g_ls.iter_mut().zip(&ls).zip(x.target).zip(&steer) {
            let lc = l.clamp(lo, hi);
            let abs = (y - sv).abs();
            let e = (-lc).exp();
            nll += abs * e + lc;
            let pass = if l > lo && l < hi {
                1.0
            } else if l == lo || l == hi {
                0.5
            } else {
                0.0
            };
            *g = (1.0 - abs * e) * inv_n * pass;
        }
        nll_mean = Some(nll * inv_n);
        if !with_grads {
            return None;
        }
        let (g_q2, g_r5) = backward(&r5, q2, &g_ls, true);
        let mut g_a5 = g_r5.unwrap_or_default();
        relu_backward(&mut g_a5, &a5);
        let (g_q1, _) = backward(&z, q1, &g_a5, false);
        Some((g_q1, g_q2))
    });
    let loss = huber + nll_mean.unwrap_or(0.0);
    if !with_grads {
        let empty = || DenseGrad {
            w: Vec::new(),
            b: Vec::new(),
        };
        return StepGrads {
            loss,
            huber,
            nll: nll_mean,
            with_grads,
            cond1: empty(),
            cond2: empty(),
            control1: empty(),
            control2: empty(),
            certainty: None,
        };
    }
    // Backward through the control and the conditional net.
    let (g_k2, g_r3) = backward(&r3, &w.control2, &g_steer, true);
    let mut g_a3 = g_r3.unwrap_or_default();
    relu_backward(&mut g_a3, &a3);
    let (g_k1, g_xc) = backward(&xc, &w.control1, &g_a3, true);
    let g_xc = g_xc.unwrap_or_default();
    let mut g_a2: Vec<f32> = g_xc
        .chunks_exact(nf + s)
        .flat_map(|row| row[nf..].iter().copied())
        .collect();
    if w.tanh {
        for (g, &cv) in g_a2.iter_mut().zip(&c) {
            *g *= 1.0 - cv * cv;
        }
    }
    let (g_c2, g_r1) = backward(&r1, &w.cond2, &g_a2, true);
    let mut g_a1 = g_r1.unwrap_or_default();
    relu_backward(&mut g_a1, &a1);
    let (g_c1, _) = backward(&u, &w.cond1, &g_a1, false);
    StepGrads {
        loss,
        huber,
        nll: nll_mean,
        with_grads,
        cond1: g_c1,
        cond2: g_c2,
        control1: g_k1,
        control2: g_k2,
        certainty,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The one-row-at-a-time product [`forward_into`] replaced.
    fn forward_rowwise(x: &[f32], n: usize, d: &Dense) -> Vec<f32> {
        let mut y = vec![0f32; n * d.out];
        for (xi, yi) in x.chunks_exact(d.inp).zip(y.chunks_exact_mut(d.out)) {
            for ((yo, wo), bo) in yi.iter_mut().zip(d.w.chunks_exact(d.inp)).zip(d.b) {
                let s: f32 = xi.iter().zip(wo).map(|(a, b)| a * b).sum();
                *yo = s + bo;
            }
        }
        y
    }

    #[test]
    fn rows_in_vector_lanes_give_the_rowwise_bits() {
        let mut rng = fusion_sim::Rng::new(7);
        for (n, inp, out) in [
            (0, 5, 3),
            (1, 1, 1),
            (7, 76, 10),
            (8, 85, 10),
            (9, 92, 1),
            (33, 69, 16),
            (32, 10, 16),
        ] {
            let mut x: Vec<f32> = (0..n * inp).map(|_| rng.normal() as f32).collect();
            // ReLU outputs: whole rows of zeros, and negative zeros.
            for (i, v) in x.iter_mut().enumerate() {
                if (i / inp) % 3 == 1 || i % 5 == 0 {
                    *v = v.max(0.0);
                }
                if i % 7 == 0 {
                    *v = -0.0;
                }
            }
            let mut w: Vec<f32> = (0..out * inp).map(|_| rng.normal() as f32).collect();
            let mut b: Vec<f32> = (0..out).map(|_| rng.normal() as f32).collect();
            // An exactly zero sum keeps its sign through a -0.0 bias: a zero
            // first row against an all-negative first output, whose products
            // are all -0.0 (so the sum's start value shows).
            b[0] = -0.0;
            if n > 0 {
                x[..inp].fill(0.0);
                for v in &mut w[..inp] {
                    *v = -v.abs() - 0.5;
                }
            }
            let d = Dense {
                w: &w,
                b: &b,
                inp,
                out,
            };
            let want = forward_rowwise(&x, n, &d);
            for portable in [false, true] {
                crate::ops::simd::FORCE_PORTABLE
                    .store(portable, std::sync::atomic::Ordering::Relaxed);
                let got = forward(&x, n, &d);
                let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(&got),
                    bits(&want),
                    "n {n} inp {inp} out {out} portable {portable}"
                );
            }
            crate::ops::simd::FORCE_PORTABLE.store(false, std::sync::atomic::Ordering::Relaxed);
        }
    }
}
