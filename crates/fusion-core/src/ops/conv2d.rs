//! 2-D convolution with bias and optional fused ReLU, forward and backward, as a
//! candle `CustomOp3` over `(x, weight, bias)` for f32 on the CPU.
//!
//! Shapes (PyTorch's `nn.Conv2d`, square kernel, groups = dilation = 1):
//! `x [B, Ci, H, W]`, `weight [Co, Ci, k, k]`, `bias [Co]` ->
//! `y [B, Co, Ho, Wo]`, `Ho = (H + 2p - k) / s + 1`; `y = relu?(conv(x) + bias)`.
//!
//! Kernel, per sample (samples in fixed groups that the threads take, [`super::cpu::par_ranges_mut`]):
//! forward `col = im2col(x_b)` `[Ci k k, Ho Wo]`, `y_b = W [Co, Ci k k] col + bias`
//! (one GEMM, bias pre-filled into the output), ReLU in place.
//! Backward in one pass from the saved output: `g = grad * (y > 0)`,
//! `db += rowsum(g)`, `dW += g col^T`, and only when `x` is part of the graph
//! (not for a first layer fed with plain data) `dx_b = col2im(W^T g)`. dW and
//! db are reduced over per-group partials, added in group order (the same
//! bits for any thread count). `col` lives in a per-thread scratch
//! buffer, re-made in the backward rather than kept from the forward.
//!
//! [`conv2d`] falls back to candle's own ops for other devices and dtypes.

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::cpu::{
    add_into, f32_slice, fill_bias, par_zeroed, relu_grad_and_bias, relu_in_place, split_gradients,
    tensor_f32, transpose_add, with_scratch, SampleKernel,
};
use super::gemm::{matmul, Mat};
use super::im2col::Geometry;

/// `relu?(conv2d(x, weight) + bias)`, trainable. Custom kernel for contiguous
/// f32 CPU tensors, candle's `conv2d` otherwise.
pub fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    padding: usize,
    relu: bool,
) -> Result<Tensor> {
    let op = Conv2dOp {
        stride,
        padding,
        relu,
    };
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?
            .apply_op3(&weight.contiguous()?, &bias.contiguous()?, op)
    } else {
        conv2d_stock(x, weight, bias, stride, padding, relu)
    }
}

/// The same computation with candle's stock ops (any device).
pub fn conv2d_stock(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    padding: usize,
    relu: bool,
) -> Result<Tensor> {
    let co = bias.dim(0)?;
    let y = x
        .conv2d(weight, padding, stride, 1, 1)?
        .broadcast_add(&bias.reshape((1, co, 1, 1))?)?;
    if relu {
        y.relu()
    } else {
        Ok(y)
    }
}

/// The op; prefer [`conv2d`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv2dOp {
    pub stride: usize,
    pub padding: usize,
    pub relu: bool,
}

const NAME: &str = "fusion-conv2d";

/// Sizes of one call, checked against each other.
#[derive(Debug, Clone, Copy)]
struct Dims {
    b: usize,
    co: usize,
    g: Geometry,
}

impl Conv2dOp {
    fn dims(&self, x: &Layout, w: &Layout, bias: &Layout) -> Result<Dims> {
        let (b, ci, h, wd) = x.shape().dims4()?;
        let (co, wci, k, k2) = w.shape().dims4()?;
        if wci != ci || k != k2 {
            bail!(
                "{NAME}: weight {:?} does not fit input {:?} (want [Co, {ci}, k, k])",
                w.shape().dims(),
                x.shape().dims()
            )
        }
        if bias.shape().dims() != [co] {
            bail!("{NAME}: bias {:?}, want [{co}]", bias.shape().dims())
        }
        let Some(g) = Geometry::conv(ci, h, wd, k, self.stride, self.padding) else {
            bail!(
                "{NAME}: kernel {k} stride {} padding {} does not fit {h}x{wd}",
                self.stride,
                self.padding
            )
        };
        Ok(Dims { b, co, g })
    }
}

impl Dims {
    fn sample(&self, relu: bool) -> ConvSample {
        ConvSample {
            co: self.co,
            g: self.g,
            relu,
        }
    }
}

/// One sample's conv, `x_b [Ci, H, W] -> y_b [Co, Ho, Wo]`: the kernels the
/// op runs per sample, shared with whole-network steps ([`super::seg_step`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvSample {
    pub co: usize,
    pub g: Geometry,
    pub relu: bool,
}

impl ConvSample {
    /// `None` when the kernel does not fit the input (see [`Geometry::conv`]).
    pub fn new(
        ci: usize,
        side: usize,
        co: usize,
        k: usize,
        s: usize,
        p: usize,
        relu: bool,
    ) -> Option<Self> {
        Some(Self {
            co,
            g: Geometry::conv(ci, side, side, k, s, p)?,
            relu,
        })
    }

    /// Elements of the weight `[Co, Ci, k, k]`.
    pub fn weight_len(&self) -> usize {
        self.co * self.g.rows()
    }
}

impl SampleKernel for ConvSample {
    /// Elements of one input sample.
    fn in_len(&self) -> usize {
        self.g.input_len()
    }

    /// Elements of one output sample.
    fn out_len(&self) -> usize {
        self.co * self.g.cols()
    }

    /// `y_b = relu?(W col(x_b) + bias)`.
    fn forward(&self, x_b: &[f32], w: &[f32], bias: &[f32], y_b: &mut [f32]) {
        let (kk, n) = (self.g.rows(), self.g.cols());
        with_scratch([kk * n], |[col]| {
            self.g.im2col(x_b, col);
            fill_bias(y_b, bias, n);
            let (w, col) = (Mat::rows(w, self.co, kk), Mat::rows(col, kk, n));
            matmul(y_b, w, col, true);
        });
        if self.relu {
            relu_in_place(y_b);
        }
    }

    /// Backward from the output `y_b` and its gradient `gy_b`: adds this
    /// sample's `dW^T` (`[Ci k k, Co]`, transposed, see below) to `dwt` and
    /// its bias gradient to `db`; writes the input gradient to `dx_b` if given.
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
        let (kk, n) = (self.g.rows(), self.g.cols());
        with_scratch([kk * n, self.out_len()], |[col, g]| {
            relu_grad_and_bias(gy_b, y_b, self.relu, n, g, db);
            self.g.im2col(x_b, col);
            // dW^T [kk, Co] += col [kk, n] * g^T [n, Co]: computed transposed
            // so that `gemm` repacks g (Co rows) rather than col (kk = Ci k k
            // rows, 8x more in the seg net).
            let (colm, gt) = (Mat::rows(col, kk, n), Mat::cols(g, n, self.co));
            matmul(dwt, colm, gt, true);
            if let Some(dx_b) = dx_b {
                // dcol [kk, n] = W^T [kk, Co] * g [Co, n], into col's buffer.
                let (wt, gm) = (Mat::cols(w, kk, self.co), Mat::rows(g, self.co, n));
                matmul(col, wt, gm, false);
                dx_b.fill(0.0);
                self.g.col2im(col, dx_b);
            }
        });
    }
    fn param_lens(&self) -> (usize, usize) {
        (self.weight_len(), self.co)
    }

    fn dwt_dims(&self) -> (usize, usize) {
        (self.g.rows(), self.co)
    }

    fn relu(&self) -> bool {
        self.relu
    }
}

impl CustomOp3 for Conv2dOp {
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
                let x_b = &x[i * per_in..(i + 1) * per_in];
                sample.forward(x_b, w, bias, y_b);
            }
        });
        Ok((CpuStorage::F32(y), Shape::from((d.b, d.co, d.g.ho, d.g.wo))))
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
        let back = Conv2dBackward {
            op: *self,
            weight: w.clone(),
            need_dx,
        };
        let flat = x.apply_op3_no_bwd(res, &grad.contiguous()?, &back)?;
        split_gradients(&flat, x, w, bias, need_dx, need_dw)
    }
}

/// `(x, y, grad_y) -> [dx (if needed), dW, db]` flattened into one vector.
struct Conv2dBackward {
    op: Conv2dOp,
    weight: Tensor,
    need_dx: bool,
}

impl CustomOp3 for Conv2dBackward {
    fn name(&self) -> &'static str {
        "fusion-conv2d-backward"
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
        let (co, _, _, _) = self.weight.dims4()?;
        let bias_layout = Layout::contiguous(co);
        let d = self.op.dims(l1, self.weight.layout(), &bias_layout)?;
        if l2.shape().dims() != [d.b, d.co, d.g.ho, d.g.wo] || l3.shape() != l2.shape() {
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
        let (kk, per_in, per_out) = (d.g.rows(), sample.in_len(), sample.out_len());
        let dx_len = if self.need_dx { d.b * per_in } else { 0 };
        let dw_len = sample.weight_len();
        // One dx part per group of samples; each returns its dW/db partial.
        let dx_per = if self.need_dx { per_in } else { 0 };
        let (mut out, partials) = par_zeroed(d.b, dx_per, dw_len + d.co, |range, dx_chunk| {
            let mut acc = vec![0.0f32; dw_len + d.co];
            let (dw, db) = acc.split_at_mut(dw_len);
            // dW^T [kk, Co], transposed into dW once per group.
            let mut dwt = vec![0.0f32; dw_len];
            for (j, i) in range.enumerate() {
                let o = i * per_out..(i + 1) * per_out;
                let dx_b = self
                    .need_dx
                    .then(|| &mut dx_chunk[j * per_in..(j + 1) * per_in]);
                let x_b = &x[i * per_in..(i + 1) * per_in];
                sample.backward(x_b, &y[o.clone()], &gy[o], &w, &mut dwt, db, dx_b);
            }
            transpose_add(&dwt, kk, d.co, dw);
            acc
        });
        debug_assert_eq!(out.len(), dx_len);
        out.resize(dx_len + dw_len + d.co, 0.0);
        for p in &partials {
            add_into(&mut out[dx_len..], p);
        }
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}
