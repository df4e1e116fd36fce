//! Depth control net: the paper's Fig. "architecture for training a model
//! controlling the steering command of a car using depth maps", exactly.
//!
//! ```text
//! depth [B, 1, 128, 128]
//!  1 conv F1=5, k5 s2, no pad   -> [B, 5, 62, 62]    perception.conv1
//!  2 ReLU
//!  3 maxpool 2/2                -> [B, 5, 31, 31]
//!  4 conv F2=5, k5 s2           -> [B, 5, 14, 14]    perception.conv2
//!  5 ReLU
//!  6 maxpool 2/2                -> [B, 5, 7, 7]
//!  7 conv F3=5, k5 s2           -> [B, 5, 2, 2]      perception.conv3
//!  8 ReLU, maxpool 2/2          -> [B, 5, 1, 1]      (the paper counts 1-8 as perception)
//!  9 flatten                    -> [B, 5]            depth features
//! 10 linear 5 -> F4=10          -> [B, 10]           control.fc1
//! 11 ReLU
//! 12 linear 10 -> 1             -> [B, 1]            steering (linear output)
//! ```
//!
//! The max-pools are the project's own op ([`crate::ops::max_pool2d`]), whose
//! backward is correct; candle's is not. The steering output is linear, as layer
//! 12 of the paper is a plain fully connected layer: Huber loss on a linear output
//! keeps its gradient near the targets' bounds (|steer| <= 1); clamp at use.

use candle_core::{bail, Module, Result, Tensor};
use candle_nn::{conv2d, linear, Conv2d, Conv2dConfig, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::ops::{conv2d_layer, detach_conv2d, detach_linear, max_pool2d, Kernels};

/// Sizes of the depth net; the defaults are the paper's.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthNetConfig {
    /// Side of the square depth map.
    pub image_size: usize,
    /// F1, F2, F3: filters of conv layers 1, 4 and 7.
    pub filters: [usize; 3],
    /// Kernel size of every conv layer.
    pub kernel_size: usize,
    /// Stride of every conv layer (no padding).
    pub stride: usize,
    /// Kernel and stride of every max-pool.
    pub pool: usize,
    /// F4: neurons of fully connected layer 10.
    pub hidden: usize,
    /// Convolution kernels: `"fused"` (the project's CPU ops, default) or
    /// `"candle"` (candle's stock ops). Same weights, same results to ~1e-6.
    pub kernels: Kernels,
}

impl Default for DepthNetConfig {
    fn default() -> Self {
        Self {
            image_size: 128,
            filters: [5, 5, 5],
            kernel_size: 5,
            stride: 2,
            pool: 2,
            hidden: 10,
            kernels: Kernels::default(),
        }
    }
}

impl DepthNetConfig {
    /// Spatial side after each conv and pool: `[128, 62, 31, 14, 7, 2, 1]` by default.
    pub fn spatial_sizes(&self) -> Result<Vec<usize>> {
        if self.kernel_size == 0 || self.stride == 0 || self.pool == 0 {
            bail!("depth net: kernel_size, stride and pool must be positive")
        }
        let mut sizes = vec![self.image_size];
        let mut s = self.image_size;
        for layer in 1..=3 {
            if s < self.kernel_size {
                bail!(
                    "depth net: conv layer {layer} sees {s}x{s}, smaller than kernel_size {}",
                    self.kernel_size
                )
            }
            s = (s - self.kernel_size) / self.stride + 1;
            sizes.push(s);
            if s < self.pool {
                bail!(
                    "depth net: max-pool after conv {layer} sees {s}x{s}, smaller than pool {}",
                    self.pool
                )
            }
            s = (s - self.pool) / self.pool + 1;
            sizes.push(s);
        }
        Ok(sizes)
    }

    /// Size of the flattened depth feature vector (F3 * side^2; 5 by default).
    pub fn feature_dim(&self) -> Result<usize> {
        let side = *self.spatial_sizes()?.last().unwrap_or(&0);
        Ok(self.filters[2] * side * side)
    }
}

/// The depth perception + control network.
#[derive(Debug, Clone)]
pub struct DepthNet {
    conv1: Conv2d,
    conv2: Conv2d,
    conv3: Conv2d,
    fc1: Linear,
    fc2: Linear,
    pool: usize,
    image_size: usize,
    kernels: Kernels,
}

impl DepthNet {
    /// Builds the net; tensors `perception.conv{1,2,3}.*` and `control.fc{1,2}.*`.
    pub fn new(cfg: &DepthNetConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.filters.contains(&0) || cfg.hidden == 0 {
            bail!("depth net: filters and hidden must be positive, got {cfg:?}")
        }
        let feature_dim = cfg.feature_dim()?;
        if feature_dim == 0 {
            bail!("depth net: empty feature vector for {cfg:?}")
        }
        let conv_cfg = Conv2dConfig {
            stride: cfg.stride,
            ..Default::default()
        };
        let p = vb.pp("perception");
        let [f1, f2, f3] = cfg.filters;
        let k = cfg.kernel_size;
        let c = vb.pp("control");
        Ok(Self {
            conv1: conv2d(1, f1, k, conv_cfg, p.pp("conv1"))?,
            conv2: conv2d(f1, f2, k, conv_cfg, p.pp("conv2"))?,
            conv3: conv2d(f2, f3, k, conv_cfg, p.pp("conv3"))?,
            fc1: linear(feature_dim, cfg.hidden, c.pp("fc1"))?,
            fc2: linear(cfg.hidden, 1, c.pp("fc2"))?,
            pool: cfg.pool,
            image_size: cfg.image_size,
            kernels: cfg.kernels,
        })
    }

    /// A copy whose weights are detached: its forward records no autograd
    /// graph (inference). It shares the weights' storage.
    pub fn detached(&self) -> Self {
        Self {
            conv1: detach_conv2d(&self.conv1),
            conv2: detach_conv2d(&self.conv2),
            conv3: detach_conv2d(&self.conv3),
            fc1: detach_linear(&self.fc1),
            fc2: detach_linear(&self.fc2),
            ..self.clone()
        }
    }

    /// Layers 1-8 and every intermediate output: `[B, 1, 128, 128] -> [B, 5, 1, 1]`.
    /// `trace`, when given, receives `(layer name, output)` after each layer.
    fn perception(
        &self,
        x: &Tensor,
        mut trace: Option<&mut Vec<(&'static str, Tensor)>>,
    ) -> Result<Tensor> {
        let (_, c, h, w) = x.dims4()?;
        if c != 1 || h != self.image_size || w != self.image_size {
            bail!(
                "depth net: expected input [B, 1, {s}, {s}], got {:?}",
                x.dims(),
                s = self.image_size
            )
        }
        let traced = trace.is_some();
        let k = self.kernels;
        let mut record = |name: &'static str, t: &Tensor| {
            if let Some(tr) = trace.as_deref_mut() {
                tr.push((name, t.clone()));
            }
        };
        // (conv output, after ReLU): one fused op, unless tracing needs the
        // conv's output before its ReLU.
        let conv_relu = |conv: &Conv2d, x: &Tensor, traced: bool| -> Result<(Tensor, Tensor)> {
            if traced {
                let y = conv2d_layer(conv, x, false, k)?;
                let r = y.relu()?;
                Ok((y, r))
            } else {
                let r = conv2d_layer(conv, x, true, k)?;
                Ok((r.clone(), r))
            }
        };
        let (y, x) = conv_relu(&self.conv1, x, traced)?; // [B, 1, 128, 128] -> [B, 5, 62, 62]
        record("conv1", &y);
        record("relu1", &x);
        let x = max_pool2d(&x, self.pool, self.pool)?; // -> [B, 5, 31, 31]
        record("pool1", &x);
        let (y, x) = conv_relu(&self.conv2, &x, traced)?; // -> [B, 5, 14, 14]
        record("conv2", &y);
        record("relu2", &x);
        let x = max_pool2d(&x, self.pool, self.pool)?; // -> [B, 5, 7, 7]
        record("pool2", &x);
        let (y, x) = conv_relu(&self.conv3, &x, traced)?; // -> [B, 5, 2, 2]
        record("conv3", &y);
        record("relu3", &x);
        let x = max_pool2d(&x, self.pool, self.pool)?; // -> [B, 5, 1, 1]
        record("pool3", &x);
        Ok(x)
    }

    /// Depth features (layers 1-9): `[B, 1, 128, 128] -> [B, 5]`.
    pub fn features(&self, x: &Tensor) -> Result<Tensor> {
        self.perception(x, None)?.flatten_from(1) // [B, 5, 1, 1] -> [B, 5]
    }

    /// Control (layers 10-12): `[B, 5] -> [B, 1]`.
    pub fn control(&self, f: &Tensor) -> Result<Tensor> {
        let h = self.fc1.forward(f)?.relu()?; // [B, 5] -> [B, 10]
        self.fc2.forward(&h) // [B, 10] -> [B, 1]
    }

    /// The control layers' tensors (layers 10-12) under their file names
    /// `control.fc{1,2}.{weight,bias}`, detached (the health gate's
    /// depth-net fallback copies them into a head).
    pub fn control_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(4);
        for (name, layer) in [("fc1", &self.fc1), ("fc2", &self.fc2)] {
            out.push((format!("control.{name}.weight"), layer.weight().detach()));
            if let Some(b) = layer.bias() {
                out.push((format!("control.{name}.bias"), b.detach()));
            }
        }
        out
    }

    /// Every layer's output in order, for inspection and shape tests:
    /// conv1, relu1, pool1, conv2, relu2, pool2, conv3, relu3, pool3, flatten,
    /// fc1, relu4, fc2.
    pub fn trace(&self, x: &Tensor) -> Result<Vec<(&'static str, Tensor)>> {
        let mut out = Vec::with_capacity(13);
        let p = self.perception(x, Some(&mut out))?;
        let f = p.flatten_from(1)?;
        out.push(("flatten", f.clone()));
        let h = self.fc1.forward(&f)?;
        out.push(("fc1", h.clone()));
        let h = h.relu()?;
        out.push(("relu4", h.clone()));
        out.push(("fc2", self.fc2.forward(&h)?));
        Ok(out)
    }
}

/// Conv layers of the perception, in order, as their tensor prefixes.
pub const CONV_LAYERS: [&str; 3] = ["perception.conv1", "perception.conv2", "perception.conv3"];

impl DepthNet {
    /// Per conv layer (see [`CONV_LAYERS`]), the filters whose ReLU output is
    /// zero on every pixel of every sample of `x` `[B, 1, 128, 128]`: dead
    /// units, which get no gradient. A dead `conv3` filter is a depth feature
    /// that is always 0.
    pub fn dead_filters(&self, x: &Tensor) -> Result<[Vec<usize>; 3]> {
        let trace = self.detached().trace(x)?;
        let mut out: [Vec<usize>; 3] = Default::default();
        for (layer, name) in ["relu1", "relu2", "relu3"].iter().enumerate() {
            let Some((_, r)) = trace.iter().find(|(n, _)| n == name) else {
                bail!("depth net: trace has no {name}")
            };
            // [B, C, H, W] -> [C, B*H*W] -> per-filter maximum [C]
            let peak = r
                .transpose(0, 1)?
                .flatten_from(1)?
                .max(1)?
                .to_vec1::<f32>()?;
            out[layer] = peak
                .iter()
                .enumerate()
                .filter(|(_, &m)| m <= 0.0)
                .map(|(f, _)| f)
                .collect();
        }
        Ok(out)
    }
}

/// Recycles the filters dead on `probe` (after ReDo, Sokar et al., ICML
/// 2023, "The dormant neuron phenomenon in deep reinforcement learning"):
/// each one's incoming weights and bias are re-drawn from the init rule and
/// the weights that read it in the next layer are zeroed, so the function
/// the net computes is unchanged while the filter can learn again. Returns
/// the count per conv layer. The depth net loses features this way during
/// training (2-4 of 5 on the quick data without it): a dead `conv3` filter is
/// a depth feature that is 0 for every input, for the depth net's control and
/// for every fusion head.
pub fn recycle_dead_filters(
    net: &DepthNet,
    varmap: &candle_nn::VarMap,
    probe: &Tensor,
    rng: &mut fusion_sim::Rng,
) -> Result<[usize; 3]> {
    let dead = net.dead_filters(probe)?;
    let k = net.conv1.weight().dim(2)?;
    // Spatial size of one feature channel in the flatten before control.fc1.
    let per_feature = net.fc1.weight().dim(1)? / net.conv3.weight().dim(0)?;
    let next: [(&str, usize); 3] = [
        (CONV_LAYERS[1], k * k),
        (CONV_LAYERS[2], k * k),
        ("control.fc1", per_feature),
    ];
    for (layer, filters) in dead.iter().enumerate() {
        for &f in filters {
            super::init::redraw_unit(varmap, CONV_LAYERS[layer], f, rng)?;
            let (prefix, width) = next[layer];
            super::init::zero_input_group(varmap, prefix, f, width)?;
        }
    }
    Ok([dead[0].len(), dead[1].len(), dead[2].len()])
}

impl Module for DepthNet {
    /// `[B, 1, 128, 128] -> [B, 1]` steering.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.control(&self.features(x)?)
    }
}
