//! 2-D max-pooling with a correct argmax backward, as a candle `CustomOp1`.
//!
//! Shapes: `[B, C, H, W] -> [B, C, (H - k) / s + 1, (W - k) / s + 1]` (floor mode,
//! no padding, as PyTorch's `nn.MaxPool2d(k, s)`): an odd trailing row or column
//! that does not fill a window is dropped, e.g. 31 -> 15 and 7 -> 3 for k = s = 2.
//!
//! Why not `Tensor::max_pool2d`: its forward is right but candle 0.11.1's backward
//! is not (gradients scaled by 1/(k*k) for even sizes, misplaced or dropped for odd
//! sizes; docs/models.md, "Max-pool"). The depth control net of the paper (Fig. "depth
//! architecture", layers 3, 6 and 9) trains through this op instead.
//!
//! Backward: the gradient of each output goes to the argmax of its window. Ties go
//! to the first maximum in row-major window order and a NaN counts as the maximum,
//! exactly as PyTorch's CPU kernel (`val > max || isnan(val)`). The argmax is
//! recomputed from the saved input in `bwd`, so the forward stores nothing extra.
//! Overlapping windows (stride < kernel) accumulate.

use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, WithDType,
};

use super::cpu::par_zeroed;
use super::simd::vector_fn;

/// Max-pool of the paper's depth net: kernel 2, stride 2.
pub fn max_pool2x2(x: &Tensor) -> Result<Tensor> {
    max_pool2d(x, 2, 2)
}

/// Floor-mode max-pool with a square `kernel` and `stride`, trainable.
/// `x`: `[B, C, H, W]`, f32 or f64, any layout.
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize) -> Result<Tensor> {
    let op = MaxPool2d::new(kernel, stride)?;
    let (_, _, h, w) = x.dims4()?;
    op.out_size(h, w)?;
    x.contiguous()?.apply_op1(op)
}

/// The op itself; prefer [`max_pool2d`], which also makes the input contiguous.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MaxPool2d {
    kernel: usize,
    stride: usize,
}

impl MaxPool2d {
    pub fn new(kernel: usize, stride: usize) -> Result<Self> {
        if kernel == 0 || stride == 0 {
            bail!("max_pool2d: kernel ({kernel}) and stride ({stride}) must be positive")
        }
        Ok(Self { kernel, stride })
    }

    /// Output height and width for an `h x w` input.
    pub fn out_size(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        if h < self.kernel || w < self.kernel {
            bail!(
                "max_pool2d: kernel {} is larger than the input {h}x{w}",
                self.kernel
            )
        }
        Ok((
            (h - self.kernel) / self.stride + 1,
            (w - self.kernel) / self.stride + 1,
        ))
    }

    /// Index (within one `h x w` plane) of the window maximum of output `(oy, ox)`.
    #[inline]
    fn argmax<T: num_like::Float>(&self, plane: &[T], w: usize, oy: usize, ox: usize) -> usize {
        let (y0, x0) = (oy * self.stride, ox * self.stride);
        let mut best = y0 * w + x0;
        let mut best_v = plane[best];
        for dy in 0..self.kernel {
            let row = (y0 + dy) * w;
            for dx in 0..self.kernel {
                let idx = row + x0 + dx;
                let v = plane[idx];
                if v > best_v || v.is_nan_() {
                    best_v = v;
                    best = idx;
                }
            }
        }
        best
    }

    fn fwd_plane<T: num_like::Float>(&self, x: &[T], dims: [usize; 4]) -> Vec<T> {
        let [b, c, h, w] = dims;
        let (ho, wo) = (
            (h - self.kernel) / self.stride + 1,
            (w - self.kernel) / self.stride + 1,
        );
        let (out, _) = par_zeroed(b * c, ho * wo, 0, |planes, part: &mut [T]| {
            for (o, p) in part.chunks_exact_mut(ho * wo).zip(planes) {
                let plane = &x[p * h * w..(p + 1) * h * w];
                if self.kernel == 2 && self.stride == 2 {
                    fwd_plane_2x2(plane, w, ho, wo, o);
                    continue;
                }
                for oy in 0..ho {
                    for ox in 0..wo {
                        o[oy * wo + ox] = plane[self.argmax(plane, w, oy, ox)];
                    }
                }
            }
        });
        out
    }

    fn bwd_plane<T: num_like::Float>(&self, x: &[T], grad_out: &[T], dims: [usize; 4]) -> Vec<T> {
        let [b, c, h, w] = dims;
        let (ho, wo) = (
            (h - self.kernel) / self.stride + 1,
            (w - self.kernel) / self.stride + 1,
        );
        let (grad_in, _) = par_zeroed(b * c, h * w, 0, |planes, part: &mut [T]| {
            for (gi, p) in part.chunks_exact_mut(h * w).zip(planes) {
                let plane = &x[p * h * w..(p + 1) * h * w];
                let go = &grad_out[p * ho * wo..(p + 1) * ho * wo];
                if self.kernel == 2 && self.stride == 2 {
                    bwd_plane_2x2(plane, go, w, ho, wo, gi);
                    continue;
                }
                for oy in 0..ho {
                    for ox in 0..wo {
                        let idx = self.argmax(plane, w, oy, ox);
                        gi[idx] += go[oy * wo + ox];
                    }
                }
            }
        });
        grad_in
    }
}

/// Position (0..4, row-major) of the maximum of a 2x2 window `[a0 a1; b0 b1]`,
/// with [`MaxPool2d::argmax`]'s rules: first maximum wins, a NaN counts as
/// the maximum (the last NaN, as there).
#[inline(always)]
fn argmax4<T: num_like::Float>(v: [T; 4]) -> (usize, T) {
    let (mut best, mut best_v) = (0, v[0]);
    for (i, &x) in v.iter().enumerate().skip(1) {
        if x > best_v || x.is_nan_() {
            best = i;
            best_v = x;
        }
    }
    (best, best_v)
}

vector_fn! {
    /// Kernel 2, stride 2 forward of one plane (the depth net's pools): two
    /// input rows per output row, no index arithmetic per window.
    fn fwd_plane_2x2[T: num_like::Float](plane: &[T], w: usize, ho: usize, wo: usize, o: &mut [T]) {
        for (oy, orow) in o.chunks_exact_mut(wo).enumerate().take(ho) {
            let r0 = &plane[2 * oy * w..][..2 * wo];
            let r1 = &plane[(2 * oy + 1) * w..][..2 * wo];
            for ((ov, a), b) in orow
                .iter_mut()
                .zip(r0.chunks_exact(2))
                .zip(r1.chunks_exact(2))
            {
                *ov = argmax4([a[0], a[1], b[0], b[1]]).1;
            }
        }
    }
}

vector_fn! {
    /// Kernel 2, stride 2 backward of one plane: each output's gradient goes to
    /// its window's argmax (windows do not overlap, so every input element of
    /// the covered rows is written once).
    ///
    /// Branch-free, with [`argmax4`]'s rules as comparisons (`t1`..`t3`: element
    /// 1, 2, 3 beats the running maximum), so the window loop vectorises; the
    /// branchy `argmax4` version was a third of the depth step.
    fn bwd_plane_2x2[T: num_like::Float](
        plane: &[T],
        go: &[T],
        w: usize,
        ho: usize,
        wo: usize,
        gi: &mut [T],
    ) {
        for (oy, grow) in go.chunks_exact(wo).enumerate().take(ho) {
            let r0 = &plane[2 * oy * w..][..2 * wo];
            let r1 = &plane[(2 * oy + 1) * w..][..2 * wo];
            let (top, bottom) = gi[2 * oy * w..(2 * oy + 2) * w].split_at_mut(w);
            let windows = r0.chunks_exact(2).zip(r1.chunks_exact(2));
            let outs = top[..2 * wo]
                .chunks_exact_mut(2)
                .zip(bottom[..2 * wo].chunks_exact_mut(2));
            for (((a, b), (t, u)), &g) in windows.zip(outs).zip(grow) {
                let beats = |x: T, best: T| (x > best) | x.is_nan_();
                let t1 = beats(a[1], a[0]);
                let m1 = if t1 { a[1] } else { a[0] };
                let t2 = beats(b[0], m1);
                let m2 = if t2 { b[0] } else { m1 };
                let t3 = beats(b[1], m2);
                let pick = |win: bool| if win { g } else { T::ZERO };
                t[0] = pick(!(t1 | t2 | t3));
                t[1] = pick(t1 & !(t2 | t3));
                u[0] = pick(t2 & !t3);
                u[1] = pick(t3);
            }
        }
    }
}

/// Contiguous slice of a storage with its `[B, C, H, W]` dims.
fn contiguous<'a, T: WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> Result<(&'a [T], [usize; 4])> {
    let (start, end) = match l.contiguous_offsets() {
        Some(o) => o,
        None => bail!("max_pool2d: {what} must be contiguous"),
    };
    let dims = match l.shape().dims() {
        &[b, c, h, w] => [b, c, h, w],
        d => bail!("max_pool2d: {what} must be [B, C, H, W], got {d:?}"),
    };
    Ok((&s.as_slice::<T>()?[start..end], dims))
}

impl CustomOp1 for MaxPool2d {
    fn name(&self) -> &'static str {
        "fusion-max-pool2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let dims = l.shape().dims4()?;
        let (ho, wo) = self.out_size(dims.2, dims.3)?;
        let shape = Shape::from((dims.0, dims.1, ho, wo));
        let out = match s {
            CpuStorage::F32(_) => {
                let (x, d) = contiguous::<f32>(s, l, "input")?;
                CpuStorage::F32(self.fwd_plane(x, d))
            }
            CpuStorage::F64(_) => {
                let (x, d) = contiguous::<f64>(s, l, "input")?;
                CpuStorage::F64(self.fwd_plane(x, d))
            }
            s => bail!("max_pool2d: unsupported dtype {:?} (f32 or f64)", s.dtype()),
        };
        Ok((out, shape))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let grad = arg
            .contiguous()?
            .apply_op2_no_bwd(&grad_res.contiguous()?, &MaxPool2dBackward(*self))?;
        Ok(Some(grad))
    }
}

/// `(input, grad_output) -> grad_input`; first-order only.
struct MaxPool2dBackward(MaxPool2d);

impl CustomOp2 for MaxPool2dBackward {
    fn name(&self) -> &'static str {
        "fusion-max-pool2d-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let dims = l1.shape().dims4()?;
        let (ho, wo) = self.0.out_size(dims.2, dims.3)?;
        if l2.shape().dims() != [dims.0, dims.1, ho, wo] {
            bail!(
                "max_pool2d backward: gradient shape {:?} does not match output [{}, {}, {ho}, {wo}]",
                l2.shape().dims(),
                dims.0,
                dims.1
            )
        }
        let out = match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => {
                let (x, d) = contiguous::<f32>(s1, l1, "input")?;
                let (g, _) = contiguous::<f32>(s2, l2, "gradient")?;
                CpuStorage::F32(self.0.bwd_plane(x, g, d))
            }
            (CpuStorage::F64(_), CpuStorage::F64(_)) => {
                let (x, d) = contiguous::<f64>(s1, l1, "input")?;
                let (g, _) = contiguous::<f64>(s2, l2, "gradient")?;
                CpuStorage::F64(self.0.bwd_plane(x, g, d))
            }
            (a, b) => bail!(
                "max_pool2d backward: unsupported dtypes {:?}, {:?}",
                a.dtype(),
                b.dtype()
            ),
        };
        Ok((out, l1.shape().clone()))
    }
}

/// The two float operations the kernels need, for f32 and f64.
mod num_like {
    pub trait Float: Copy + Default + PartialOrd + std::ops::AddAssign + Send + Sync {
        const ZERO: Self;
        fn is_nan_(self) -> bool;
    }
    impl Float for f32 {
        const ZERO: Self = 0.0;
        fn is_nan_(self) -> bool {
            self.is_nan()
        }
    }
    impl Float for f64 {
        const ZERO: Self = 0.0;
        fn is_nan_(self) -> bool {
            self.is_nan()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use std::sync::atomic::Ordering;

    /// Hand-computed reference: forward values, and the gradient of
    /// `sum(pool(x) * g)` w.r.t. `x` for output weights `g = 1, 2, 3, ...`.
    fn check(h: usize, w: usize, x: &[f32], out: &[f32], grad: &[f32]) {
        let dev = Device::Cpu;
        let xv = Var::from_slice(x, (1, 1, h, w), &dev).unwrap();
        let y = max_pool2x2(xv.as_tensor()).unwrap();
        let (ho, wo) = (h / 2, w / 2);
        assert_eq!(y.dims(), &[1, 1, ho, wo]);
        assert_eq!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), out);
        let gw: Vec<f32> = (1..=ho * wo).map(|v| v as f32).collect();
        let gw = Tensor::from_slice(&gw, (1, 1, ho, wo), &dev).unwrap();
        let loss = (y * gw).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let g = grads.get(&xv).unwrap().flatten_all().unwrap();
        assert_eq!(g.to_vec1::<f32>().unwrap(), grad);
    }

    #[test]
    fn gradient_4x4_with_ties_goes_to_first_max() {
        #[rustfmt::skip]
        let x = [
            1., 1.,   0., 5.,
            1., 1.,   5., 5.,

            2., 0.,   -1., -3.,
            0., 3.,   -2., -1.,
        ];
        // window (0,0): all 1 -> first (0,0); window (0,1): 5 at (0,3) first;
        // window (1,0): 3 at (3,1); window (1,1): -1 at (2,2) first of the ties.
        #[rustfmt::skip]
        let grad = [
            1., 0.,   0., 2.,
            0., 0.,   0., 0.,

            0., 0.,   4., 0.,
            0., 3.,   0., 0.,
        ];
        check(4, 4, &x, &[1., 5., 3., -1.], &grad);
    }

    #[test]
    fn gradient_5x5_drops_last_row_and_column() {
        // The last row and column hold the largest values but no window covers
        // them (floor mode): they must get no gradient.
        #[rustfmt::skip]
        let x = [
            0., 2.,   1., 1.,   9.,
            2., 0.,   0., 4.,   9.,

            7., 7.,   3., 3.,   9.,
            7., 7.,   3., 8.,   9.,

            9., 9.,   9., 9.,   9.,
        ];
        #[rustfmt::skip]
        let grad = [
            0., 1.,   0., 0.,   0.,
            0., 0.,   0., 2.,   0.,

            3., 0.,   0., 0.,   0.,
            0., 0.,   0., 4.,   0.,

            0., 0.,   0., 0.,   0.,
        ];
        check(5, 5, &x, &[2., 4., 7., 8.], &grad);
    }

    #[test]
    fn forward_matches_candle_on_odd_and_even_sizes() {
        let dev = Device::Cpu;
        let mut rng = fusion_sim::Rng::new(3);
        for (h, w) in [(62, 62), (31, 31), (14, 14), (7, 7), (2, 2), (5, 8)] {
            let n = 2 * 3 * h * w;
            let data: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
            let x = Tensor::from_vec(data, (2, 3, h, w), &dev).unwrap();
            let ours = max_pool2x2(&x).unwrap();
            let theirs = x.max_pool2d(2).unwrap();
            assert_eq!(ours.dims(), theirs.dims());
            let d = (ours - theirs).unwrap().abs().unwrap().max_all().unwrap();
            assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0, "{h}x{w}");
        }
    }

    #[test]
    fn gradient_sums_to_upstream_and_handles_strided_input() {
        // Each output passes its whole gradient to exactly one input, also for a
        // transposed (non-contiguous) input.
        let dev = Device::Cpu;
        let mut rng = fusion_sim::Rng::new(5);
        let data: Vec<f32> = (0..2 * 7 * 9).map(|_| rng.normal() as f32).collect();
        let xv = Var::from_vec(data, (1, 2, 9, 7), &dev).unwrap();
        let xt = xv.as_tensor().transpose(2, 3).unwrap(); // [1, 2, 7, 9]
        let y = max_pool2d(&xt, 2, 2).unwrap(); // [1, 2, 3, 4]
        assert_eq!(y.dims(), &[1, 2, 3, 4]);
        let grads = y.sum_all().unwrap().backward().unwrap();
        let gx = grads.get(&xv).unwrap();
        assert_eq!(gx.dims(), &[1, 2, 9, 7]);
        let total = gx.sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(total, 24.0);
        let ones = gx.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(ones.iter().all(|&v| v == 0.0 || v == 1.0));
    }

    #[test]
    fn kernel_2x2_fast_path_matches_the_general_window_loop() {
        // Few distinct values (ties) and some NaNs, odd and even sizes.
        let mut rng = fusion_sim::Rng::new(8);
        let op = MaxPool2d::new(2, 2).unwrap();
        for (h, w) in [(62, 62), (31, 31), (7, 7), (5, 8), (2, 3)] {
            let x: Vec<f32> = (0..2 * h * w)
                .map(|_| match rng.below(20) {
                    0 => f32::NAN,
                    v => (v % 4) as f32,
                })
                .collect();
            let (ho, wo) = op.out_size(h, w).unwrap();
            let g: Vec<f32> = (0..2 * ho * wo).map(|i| i as f32 + 1.0).collect();
            // The vector_fn! kernels' widest copy on this CPU and the
            // portable one.
            let run = |portable: bool| {
                crate::ops::simd::FORCE_PORTABLE.store(portable, Ordering::Relaxed);
                let out = (
                    op.fwd_plane(&x, [1, 2, h, w]),
                    op.bwd_plane(&x, &g, [1, 2, h, w]),
                );
                crate::ops::simd::FORCE_PORTABLE.store(false, Ordering::Relaxed);
                out
            };
            let ((y, gx), (y_portable, gx_portable)) = (run(false), run(true));
            let (mut y_ref, mut gx_ref) = (vec![0f32; y.len()], vec![0f32; x.len()]);
            for p in 0..2 {
                let plane = &x[p * h * w..(p + 1) * h * w];
                for oy in 0..ho {
                    for ox in 0..wo {
                        let i = op.argmax(plane, w, oy, ox);
                        y_ref[(p * ho + oy) * wo + ox] = plane[i];
                        gx_ref[p * h * w + i] += g[(p * ho + oy) * wo + ox];
                    }
                }
            }
            let same =
                |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(u, v)| u.to_bits() == v.to_bits());
            assert!(same(&y, &y_ref), "forward {h}x{w}");
            assert!(same(&gx, &gx_ref), "backward {h}x{w}");
            assert!(same(&y_portable, &y_ref), "portable forward {h}x{w}");
            assert!(same(&gx_portable, &gx_ref), "portable backward {h}x{w}");
        }
    }

    #[test]
    fn rejects_bad_input() {
        let x = Tensor::zeros((1, 1, 1, 3), DType::F32, &Device::Cpu).unwrap();
        assert!(max_pool2x2(&x).is_err());
        let x = Tensor::zeros((1, 4, 4), DType::F32, &Device::Cpu).unwrap();
        assert!(max_pool2x2(&x).is_err());
        assert!(MaxPool2d::new(0, 2).is_err());
    }
}
