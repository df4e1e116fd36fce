//! Custom candle ops the models train through.
//!
//! - [`maxpool`]: floor-mode 2-D max-pool with a tested argmax backward (candle
//!   0.11.1's own `max_pool2d` backward is wrong, docs/models.md).
//! - [`conv2d`], [`conv_transpose2d`]: convolution and transposed convolution
//!   with bias and fused ReLU, forward and backward, lowered to a GEMM
//!   ([`im2col`], [`gemm`]); f32 on the CPU, candle's stock ops elsewhere.
//! - [`dense`]: a dense layer whose forward goes through [`gemm`], whose
//!   inner dimension is cut into fixed pieces (the same bits on every CPU).
//! - [`cross_entropy`]: per-pixel softmax cross-entropy over `[B, C, H, W]`
//!   and its gradient, each in one pass (`crate::train::pixel_cross_entropy`).
//! - [`entropy`]: the seg decoder's per-pixel class entropy (the RGB health
//!   probe) in one pass, with [`exp`]'s vectorised `e^x`.
//!
//! - [`fusion_step`]: the conditional fusion heads' training step (forward,
//!   loss and gradients) in plain loops, without candle's per-op dispatch.
//! - [`adamw`]: the optimiser's fused in-place moment and weight updates.
//! - [`peak`]: the FMA loop that measures the machine's FP32 peak (the
//!   roofline of `crate::bench::roofline`).
//!
//! Which convolution kernels the models use is [`Kernels`], a key of their
//! configs (docs/performance.md has the measured difference).

// The kernels: the one module of the crate where `unsafe` is allowed
// (docs/architecture.md, "Unsafe code").
#![allow(unsafe_code)]

pub(crate) mod adamw;
pub mod conv2d;
pub mod conv_transpose2d;
pub mod cpu;
pub mod cross_entropy;
pub mod dense;
pub mod entropy;
pub mod exp;
pub mod fusion_step;
pub mod gemm;
pub mod im2col;
pub mod maxpool;
pub mod peak;
pub mod seg_step;
pub(crate) mod simd;

pub use conv2d::{conv2d, conv2d_stock, Conv2dOp};
pub use conv_transpose2d::{conv_transpose2d, conv_transpose2d_stock, ConvTranspose2dOp};
pub use cross_entropy::PixelCrossEntropy;
pub use dense::dense_layer;
pub use maxpool::{max_pool2d, max_pool2x2, MaxPool2d};

use serde::{Deserialize, Serialize};

/// Convolution kernels of a model (`kernels = "fused" | "candle"` in TOML).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Kernels {
    /// This module's ops (bias and ReLU fused) for f32 CPU tensors; candle's
    /// stock ops on other devices and dtypes, so a CUDA build still works.
    #[default]
    Fused,
    /// candle's stock `conv2d` / `conv_transpose2d` + bias add + ReLU, everywhere.
    Candle,
}

use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2d, ConvTranspose2d, Linear};

/// `relu(y)` when `relu`, else `y`: the unfused tail of a conv layer.
fn relu_if(y: Tensor, relu: bool) -> Result<Tensor> {
    if relu {
        y.relu()
    } else {
        Ok(y)
    }
}

/// `relu?(layer(x))` for a candle-nn conv layer, through [`conv2d`] when
/// `kernels` is `Fused` and the layer is a plain one (bias, no groups or
/// dilation), else through the layer's own `forward`.
pub fn conv2d_layer(layer: &Conv2d, x: &Tensor, relu: bool, kernels: Kernels) -> Result<Tensor> {
    let c = layer.config();
    match (kernels, layer.bias()) {
        (Kernels::Fused, Some(b)) if c.groups == 1 && c.dilation == 1 => {
            conv2d(x, layer.weight(), b, c.stride, c.padding, relu)
        }
        _ => relu_if(layer.forward(x)?, relu),
    }
}

/// `relu?(layer(x))` for a candle-nn transposed conv layer; see [`conv2d_layer`].
pub fn conv_transpose2d_layer(
    layer: &ConvTranspose2d,
    x: &Tensor,
    relu: bool,
    kernels: Kernels,
) -> Result<Tensor> {
    let c = layer.config();
    match (kernels, layer.bias()) {
        (Kernels::Fused, Some(b)) if c.dilation == 1 && c.output_padding == 0 => {
            conv_transpose2d(x, layer.weight(), b, c.stride, c.padding, relu)
        }
        _ => relu_if(layer.forward(x)?, relu),
    }
}

/// The layer with detached weights: a forward through it records no graph
/// (inference); it shares the weights' storage, so it sees later updates.
pub fn detach_conv2d(l: &Conv2d) -> Conv2d {
    Conv2d::new(
        l.weight().detach(),
        l.bias().map(Tensor::detach),
        *l.config(),
    )
}

/// See [`detach_conv2d`].
pub fn detach_conv_transpose2d(l: &ConvTranspose2d) -> ConvTranspose2d {
    ConvTranspose2d::new(
        l.weight().detach(),
        l.bias().map(Tensor::detach),
        *l.config(),
    )
}

/// See [`detach_conv2d`].
pub fn detach_linear(l: &Linear) -> Linear {
    Linear::new(l.weight().detach(), l.bias().map(Tensor::detach))
}
