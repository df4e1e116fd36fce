//! The seg decoder's per-pixel class entropy (the RGB health probe of
//! `crate::models::health::mean_entropy`) in one pass per sample.
//!
//! `models::health::mean_entropy` is the definition: candle's `log_softmax`
//! over the classes, then `-(exp(logp) * logp).sum(1)` and the mean over the
//! pixels. In candle that is eleven full-size passes, each allocating a
//! tensor as large as the logits (33 MB for a batch of 64 at 8 x 128 x 128);
//! the corrupted-row bank (`crate::features::bank`) runs it on every row, and
//! it took about as long as the seg network itself. [`pixel_entropy`] does the
//! same float operations in the same order per pixel (max, `x - max`, `exp`,
//! the class sum from 0, `ln`, `x - max - ln`, `exp(logp) * logp`, the class
//! sum from 0, the negation), with one difference: `exp` is
//! [`super::exp`]'s vectorised one (glibc's scalar `expf` was 11% of a bank
//! build), within 2 ulp of `f32::exp`, so the result is within float noise
//! of the definition, not its bits. The mean over the pixels stays candle's
//! (`Tensor::mean`). Tested against the definition in `tests/ops.rs`.

use candle_core::{bail, Device, Result, Tensor};
use rayon::prelude::*;

use super::cpu::with_f32_slices;
use super::exp::exp;
use super::simd::vector_fn;

/// Per-pixel entropy (nats) of the class softmax of f32 CPU `logits`
/// `[B, C, H, W]`: `[B, H * W]`. Samples run in parallel, each on its own.
pub fn pixel_entropy(logits: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = logits.dims4()?;
    let px = h * w;
    if c == 0 {
        bail!("pixel_entropy: logits have no classes");
    }
    let logits = logits.contiguous()?;
    let mut out = vec![0f32; b * px];
    with_f32_slices(&[&logits], "pixel_entropy", |s| {
        out.par_chunks_mut(px.max(1))
            .zip(s[0].par_chunks(c * px.max(1)))
            .for_each(|(dst, x)| sample_entropy(x, c, px, dst));
    })?;
    Tensor::from_vec(out, (b, px), &Device::Cpu)
}

/// The mean per-pixel entropy of each sample of `logits`: `[B]`, within
/// float noise of `models::health::mean_entropy` (see the module docs).
pub fn mean_entropy(logits: &Tensor) -> Result<Vec<f32>> {
    pixel_entropy(logits)?.mean(1)?.to_vec1::<f32>()
}

vector_fn! {
    /// One sample: `x` is `[C, px]`, `dst` `[px]`.
    fn sample_entropy(x: &[f32], c: usize, px: usize, dst: &mut [f32]) {
        // Per-pixel class values of a strip of pixels at once, so the loops over
        // a plane stay sequential in memory.
        const STRIP: usize = 64;
        let mut diff = [[0f32; STRIP]; 16];
        let mut scratch = Vec::new();
        let rows: &mut [[f32; STRIP]] = if c <= diff.len() {
            &mut diff[..c]
        } else {
            scratch.resize(c, [0f32; STRIP]);
            &mut scratch
        };
        for start in (0..px).step_by(STRIP) {
            let n = STRIP.min(px - start);
            // max over the classes, first value kept on ties (candle's fold).
            let mut max = [0f32; STRIP];
            max[..n].copy_from_slice(&x[start..start + n]);
            for k in 1..c {
                let plane = &x[k * px + start..k * px + start + n];
                for (m, &v) in max[..n].iter_mut().zip(plane) {
                    if *m < v {
                        *m = v;
                    }
                }
            }
            let mut sum = [0f32; STRIP];
            for (k, row) in rows.iter_mut().enumerate() {
                let plane = &x[k * px + start..k * px + start + n];
                for j in 0..n {
                    let d = plane[j] - max[j];
                    row[j] = d;
                    sum[j] += exp(d);
                }
            }
            let mut ln = [0f32; STRIP];
            for j in 0..n {
                ln[j] = sum[j].ln();
            }
            let mut ent = [0f32; STRIP];
            for row in rows.iter() {
                for j in 0..n {
                    let logp = row[j] - ln[j];
                    ent[j] += exp(logp) * logp;
                }
            }
            for j in 0..n {
                dst[start + j] = -ent[j];
            }
        }
    }
}
