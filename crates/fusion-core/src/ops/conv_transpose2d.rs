//! 2-D transposed convolution with bias and optional fused ReLU, forward and
//! backward, as a candle `CustomOp3` over `(x, weight, bias)` for f32 on the CPU.
//!
//! Shapes (PyTorch's `nn.ConvTranspose2d`, square kernel, output_padding =
//! dilation = 0/1, groups = 1): `x [B, Ci, H, W]`, `weight [Ci, Co, k, k]`,
//! `bias [Co]` -> `y [B, Co, Ho, Wo]`, `Ho = (H - 1) s - 2p + k`.
//!
//! A transposed conv is the adjoint of the conv from `[Co, Ho, Wo]` to
//! `[Ci, H, W]` with the same weight, so it uses that conv's column geometry
//! (`rows = Co k k`, `cols = H W`). Per sample (samples split over threads):
//! forward `col = W^T x_b` (`[Co k k, Ci] [Ci, H W]`, one GEMM), `y_b = bias +
//! col2im(col)`, ReLU. Backward from the saved output: `g = grad * (y > 0)`,
//! `db += rowsum(g)`, `dcol = im2col(g)`, `dW += x_b dcol^T`, and if `x` is in
//! the graph `dx_b = W dcol`.
//!
//! [`conv_transpose2d`] falls back to candle's own ops for other devices and
//! dtypes.

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::cpu::{
    add_into, f32_slice, fill_bias, par_zeroed, relu_grad_and_bias, relu_in_place, split_gradients,
    tensor_f32, transpose_add, with_scratch, SampleKernel,
};
use super::gemm::{matmul, Mat};
use super::im2col::Geometry;

/// `relu?(conv_transpose2d(x, weight) + bias)`, trainable. Custom kernel for
/// f32 CPU tensors, candle's `conv_transpose2d` otherwise.
pub fn conv_transpose2d(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    padding: usize,
    relu: bool,
) -> Result<Tensor> {
    let op = ConvTranspose2dOp {
        stride,
        padding,
        relu,
    };
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?
            .apply_op3(&weight.contiguous()?, &bias.contiguous()?, op)
    } else {
        conv_transpose2d_stock(x, weight, bias, stride, padding, relu)
    }
}

/// The same computation with candle's stock ops (any device).
pub fn conv_transpose2d_stock(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    padding: usize,
    relu: bool,
) -> Result<Tensor> {
    let co = bias.dim(0)?;
    let y = x
        .conv_transpose2d(weight, padding, 0, stride, 1)?
        .broadcast_add(&bias.reshape((1, co, 1, 1))?)?;
    if relu {
        y.relu()
    } else {
        Ok(y)
    }
}

/// The op; prefer [`conv_transpose2d`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvTranspose2dOp {
    pub stride: usize,
    pub padding: usize,
    pub relu: bool,
}

const NAME: &str = "fusion-conv-transpose2d";

#[derive(Debug, Clone, Copy)]
struct Dims {
    b: usize,
    ci: usize,
    /// The adjoint conv: from `[Co, Ho, Wo]` (its "input") to `[Ci, H, W]`.
    g: Geometry,
}

impl ConvTranspose2dOp {
    fn dims(&self, x: &Layout, w: &Layout, bias: &Layout) -> Result<Dims> {
        let (b, ci, h, wd) = x.shape().dims4()?;
        let (wci, co, k, k2) = w.shape().dims4()?;
        if wci != ci || k != k2 {
            bail!(
                "{NAME}: weight {:?} does not fit input {:?} (want [{ci}, Co, k, k])",
                w.shape().dims(),
                x.shape().dims()
            )
        }
        if bias.shape().dims() != [co] {
            bail!("{NAME}: bias {:?}, want [{co}]", bias.shape().dims())
        }
        let (s, p) = (self.stride, self.padding);
        match ConvTransposeSample::new(ci, (h, wd), co, k, s, p, self.relu) {
            Some(sample) => Ok(Dims { b, ci, g: sample.g }),
            None => bail!(
                "{NAME}: kernel {k} stride {s} padding {p} does not fit {h}x{wd} (padding too large for the kernel, or no output size maps back to it)"
            ),
        }
    }
}

impl Dims {
    fn sample(&self, relu: bool) -> ConvTransposeSample {
        ConvTransposeSample {
            ci: self.ci,
            g: self.g,
            relu,
        }
    }
}

/// One sample's transposed conv, `x_b [Ci, H, W] -> y_b [Co, Ho, Wo]`: the
/// kernels the op runs per sample, shared with whole-network steps
/// ([`super::seg_step`]). `g` is the adjoint conv's geometry (from `[Co, Ho,
/// Wo]` to `[Ci, H, W]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvTransposeSample {
    pub ci: usize,
    pub g: Geometry,
    pub relu: bool,
}

impl ConvTransposeSample {
    /// From an `h x w` input; `None` when the sizes do not fit (the padding
    /// is too large for the kernel, or no output size maps back to `h x w`).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        ci: usize,
        (h, w): (usize, usize),
        co: usize,
        k: usize,
        s: usize,
        p: usize,
        relu: bool,
    ) -> Option<Self> {
        let size = |n: usize| ((n.max(1) - 1) * s + k).checked_sub(2 * p);
        let g = Geometry::conv(co, size(h)?, size(w)?, k, s, p)?;
        (g.ho == h && g.wo == w && h > 0 && w > 0).then_some(Self { ci, g, relu })
    }

    /// Elements of the weight `[Ci, Co, k, k]`.
    pub fn weight_len(&self) -> usize {
        self.ci * self.g.rows()
    }
}

impl SampleKernel for ConvTransposeSample {
    /// Elements of one input sample.
    fn in_len(&self) -> usize {
        self.ci * self.g.cols()
    }

    /// Elements of one output sample.
    fn out_len(&self) -> usize {
        self.g.input_len()
    }

    /// `y_b = relu?(bias + col2im(W^T x_b))`.
    fn forward(&self, x_b: &[f32], w: &[f32], bias: &[f32], y_b: &mut [f32]) {
        let (rows, n) = (self.g.rows(), self.g.cols());
        with_scratch([rows * n], |[col]| {
            // col [Co k k, H W] = W^T [Co k k, Ci] * x_b [Ci, H W]
            let (wt, x_b) = (Mat::cols(w, rows, self.ci), Mat::rows(x_b, self.ci, n));
            matmul(col, wt, x_b, false);
            fill_bias(y_b, bias, self.g.h * self.g.w);
            self.g.col2im(col, y_b);
        });
        if self.relu {
            relu_in_place(y_b);
        }
    }

    /// Backward from the output `y_b` and its gradient `gy_b`: adds this
    /// sample's `dW^T` (`[Co k k, Ci]`) to `dwt` and its bias gradient to
    /// `db`; writes the input gradient to `dx_b` if given.
    fn backward(
        &self,
        x_b: &[f32],
        y_b: &[f32],
        gy_b: &[f32],
        w: &[f32],
        dwt: &mut [f32],
        db: &mut [f32],
        dx_b: Option<&mut [f32]>,
    ) {
        let (rows, n) = (self.g.rows(), self.g.cols());
        with_scratch([self.out_len(), rows * n], |[g, dcol]| {
            relu_grad_and_bias(gy_b, y_b, self.relu, self.g.h * self.g.w, g, db);
            self.g.im2col(g, dcol);
            // dW^T [Co k k, Ci] += dcol [Co k k, H W] * x_b^T [H W, Ci]:
            // transposed so that `gemm` repacks x_b, not dcol (8x larger).
            let (dcolm, xt) = (Mat::rows(dcol, rows, n), Mat::cols(x_b, n, self.ci));
            matmul(dwt, dcolm, xt, true);
            if let Some(dx_b) = dx_b {
                // dx_b [Ci, H W] = W [Ci, Co k k] * dcol [Co k k, H W]
                let (wm, dcolm) = (Mat::rows(w, self.ci, rows), Mat::rows(dcol, rows, n));
                matmul(dx_b, wm, dcolm, false);
            }
        });
    }
    fn param_lens(&self) -> (usize, usize) {
        (self.weight_len(), self.g.c)
    }

    fn dwt_dims(&self) -> (usize, usize) {
        (self.g.rows(), self.ci)
    }

    fn relu(&self) -> bool {
        self.relu
    }
}

impl CustomOp3 for ConvTranspose2dOp {
    fn name(&self) -> &'static str {
        NAME
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = self.dims(l1, l2, l3)?;
        let x = f32_slice(s1, l1, NAME, "input")?;
        let w = f32_slice(s2, l2, NAME, "weight")?;
        let bias = f32_slice(s3, l3, NAME, "bias")?;
        let sample = d.sample(self.relu);
        let (per_in, per_out) = (sample.in_len(), sample.out_len());
        let (y, _) = par_zeroed(d.b, per_out, 0, |range, part| {
            for (y_b, i) in part.chunks_exact_mut(per_out).zip(range) {
                sample.forward(&x[i * per_in..(i + 1) * per_in], w, bias, y_b);
            }
        });
        Ok((CpuStorage::F32(y), Shape::from((d.b, d.g.c, d.g.h, d.g.w))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let need_dx = x.track_op();
        let need_dw = w.track_op() || bias.track_op();
        if !need_dx && !need_dw {
            return Ok((None, None, None));
        }
        let back = ConvTranspose2dBackward {
            op: *self,
            weight: w.clone(),
            need_dx,
        };
        let flat = x.apply_op3_no_bwd(res, &grad.contiguous()?, &back)?;
        split_gradients(&flat, x, w, bias, need_dx, need_dw)
    }
}

/// `(x, y, grad_y) -> [dx (if needed), dW, db]` flattened into one vector.
struct ConvTranspose2dBackward {
    op: ConvTranspose2dOp,
    weight: Tensor,
    need_dx: bool,
}

impl CustomOp3 for ConvTranspose2dBackward {
    fn name(&self) -> &'static str {
        "fusion-conv-transpose2d-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let w = tensor_f32(&self.weight, NAME, "weight")?;
        let (_, co, _, _) = self.weight.dims4()?;
        let bias_layout = Layout::contiguous(co);
        let d = self.op.dims(l1, self.weight.layout(), &bias_layout)?;
        if l2.shape().dims() != [d.b, d.g.c, d.g.h, d.g.w] || l3.shape() != l2.shape() {
            bail!(
                "{NAME} backward: output {:?} / gradient {:?} do not match the input",
                l2.shape().dims(),
                l3.shape().dims()
            )
        }
        let x = f32_slice(s1, l1, NAME, "input")?;
        let y = f32_slice(s2, l2, NAME, "output")?;
        let gy = f32_slice(s3, l3, NAME, "gradient")?;
        let sample = d.sample(self.op.relu);
        let (rows, per_in, per_out) = (d.g.rows(), sample.in_len(), sample.out_len());
        let dx_len = if self.need_dx { d.b * per_in } else { 0 };
        let dw_len = sample.weight_len();
        let dx_per = if self.need_dx { per_in } else { 0 };
        let (mut out, partials) = par_zeroed(d.b, dx_per, dw_len + co, |range, dx_chunk| {
            let mut acc = vec![0.0f32; dw_len + co];
            let (dw, db) = acc.split_at_mut(dw_len);
            // dW^T [Co k k, Ci], transposed into dW once per group.
            let mut dwt = vec![0.0f32; dw_len];
            for (j, i) in range.enumerate() {
                let o = i * per_out..(i + 1) * per_out;
                let dx_b = self
                    .need_dx
                    .then(|| &mut dx_chunk[j * per_in..(j + 1) * per_in]);
                let x_b = &x[i * per_in..(i + 1) * per_in];
                sample.backward(x_b, &y[o.clone()], &gy[o], &w, &mut dwt, db, dx_b);
            }
            transpose_add(&dwt, rows, d.ci, dw);
            acc
        });
        debug_assert_eq!(out.len(), dx_len);
        out.resize(dx_len + dw_len + co, 0.0);
        for p in &partials {
            add_into(&mut out[dx_len..], p);
        }
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}
