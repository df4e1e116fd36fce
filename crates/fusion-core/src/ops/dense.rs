//! A dense layer, `y = x W^T + b` (PyTorch's `nn.Linear`), as a candle
//! `CustomOp3` over `(x [B, in], weight [out, in], bias [out])` for f32 on
//! the CPU: the forward through [`super::gemm::matmul`], the backward with
//! candle's ops (their inner dimensions are `out` and `B`, short).
//!
//! Why not candle's `Linear`: candle hands `gemm` the whole inner dimension,
//! and `gemm` blocks a long one by the CPU's L1 cache, so the seg encoder's
//! 8192 -> 64 layer had other bits on another machine ([`super::gemm::MAX_DEPTH`]).
//! [`super::gemm::matmul`] cuts it into fixed pieces instead. The product is
//! formed first and the bias added after, as candle's `Linear` does.
//!
//! [`dense_layer`] uses candle's `Linear` wherever the kernels are `candle`,
//! the device is not the CPU or the dtype not f32.

use candle_core::{bail, CpuStorage, CustomOp3, DType, Layout, Module, Result, Shape, Tensor};
use candle_nn::Linear;

use super::cpu::f32_slice;
use super::gemm::{matmul, Mat};
use super::Kernels;

const NAME: &str = "dense";

/// `layer(x)` for a 2-D `x [B, in]`: through [`DenseForward`] when `kernels` is
/// `Fused`, `x` is f32 on the CPU and the layer has a bias, else through the
/// layer's own `forward`. Both are trainable.
pub fn dense_layer(layer: &Linear, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
    match (kernels, layer.bias()) {
        (Kernels::Fused, Some(b))
            if x.device().is_cpu() && x.dtype() == DType::F32 && x.rank() == 2 =>
        {
            x.contiguous()?.apply_op3(
                &layer.weight().contiguous()?,
                &b.contiguous()?,
                DenseForward,
            )
        }
        _ => layer.forward(x),
    }
}

/// The op of [`dense_layer`].
#[derive(Debug, Clone, Copy)]
pub struct DenseForward;

impl CustomOp3 for DenseForward {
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
        let (b, k) = l1.shape().dims2()?;
        let (n, kw) = l2.shape().dims2()?;
        if kw != k || l3.shape().dims() != [n] {
            bail!(
                "{NAME}: input {:?}, weight {:?}, bias {:?}",
                l1.shape(),
                l2.shape(),
                l3.shape()
            )
        }
        let x = f32_slice(s1, l1, NAME, "input")?;
        let w = f32_slice(s2, l2, NAME, "weight")?;
        let bias = f32_slice(s3, l3, NAME, "bias")?;
        let mut y = vec![0f32; b * n];
        // [B, in] x [in, out] (the weight seen transposed, as candle's `Linear`).
        matmul(&mut y, Mat::rows(x, b, k), Mat::cols(w, k, n), false);
        for row in y.chunks_exact_mut(n) {
            for (v, &c) in row.iter_mut().zip(bias) {
                *v += c;
            }
        }
        Ok((CpuStorage::F32(y), Shape::from((b, n))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dx = if x.track_op() {
            Some(grad.matmul(w)?) // [B, out] x [out, in]
        } else {
            None
        };
        let dw = if w.track_op() {
            Some(grad.t()?.matmul(x)?) // [out, B] x [B, in]
        } else {
            None
        };
        let db = if bias.track_op() {
            Some(grad.sum(0)?) // [out]
        } else {
            None
        };
        Ok((dx, dw, db))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn layer(n: usize, k: usize, seed: u64) -> Linear {
        let mut rng = fusion_sim::Rng::new(seed);
        let w: Vec<f32> = (0..n * k).map(|_| rng.normal() as f32 * 0.05).collect();
        let b: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
        let dev = Device::Cpu;
        Linear::new(
            Tensor::from_vec(w, (n, k), &dev).unwrap(),
            Some(Tensor::from_vec(b, n, &dev).unwrap()),
        )
    }

    #[test]
    fn computes_what_candles_linear_computes() {
        let mut rng = fusion_sim::Rng::new(7);
        // Inner dimensions below, at and above one gemm piece (512), and the
        // seg encoder's 8192.
        for (b, k, n) in [
            (1, 5, 10),
            (3, 512, 7),
            (4, 513, 64),
            (2, 1300, 3),
            (5, 8192, 64),
        ] {
            let l = layer(n, k, k as u64);
            let xs: Vec<f32> = (0..b * k).map(|_| rng.normal() as f32).collect();
            let x = Tensor::from_vec(xs, (b, k), &Device::Cpu).unwrap();
            let got = dense_layer(&l, &x, Kernels::Fused).unwrap();
            let want = l.forward(&x).unwrap();
            assert_eq!(got.dims(), [b, n]);
            let err = (got - want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(err < 1e-4, "{b}x{k}x{n}: max error {err}");
        }
    }

    #[test]
    fn its_gradients_are_candles() {
        let l = layer(3, 700, 1);
        let dev = Device::Cpu;
        let mut rng = fusion_sim::Rng::new(3);
        let xs: Vec<f32> = (0..2 * 700).map(|_| rng.normal() as f32).collect();
        let x = Var::from_tensor(&Tensor::from_vec(xs, (2, 700), &dev).unwrap()).unwrap();
        let w = Var::from_tensor(l.weight()).unwrap();
        let b = Var::from_tensor(l.bias().unwrap()).unwrap();
        let trainable = Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
        let target = Tensor::new(&[[1f32, -2., 0.5], [0.1, 0.2, 0.3]], &dev).unwrap();
        let grads = |kernels| {
            let y = dense_layer(&trainable, x.as_tensor(), kernels).unwrap();
            let loss = (y - &target).unwrap().sqr().unwrap().sum_all().unwrap();
            loss.backward().unwrap()
        };
        let (fused, candle) = (grads(Kernels::Fused), grads(Kernels::Candle));
        for v in [&x, &w, &b] {
            let (a, c) = (
                fused.get(v.as_tensor()).unwrap(),
                candle.get(v.as_tensor()).unwrap(),
            );
            let err = (a - c).unwrap().abs().unwrap().max_all().unwrap();
            assert!(err.to_scalar::<f32>().unwrap() < 1e-4);
        }
    }
}
