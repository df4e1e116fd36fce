//! Segmentation encoder-decoder without skip connections (paper, section
//! "Method": RGB 128x128 -> latent semantic embedding D = 64 -> per-pixel class
//! logits; after Larsen et al. ICML 2016). Only the encoder is used downstream
//! (the fusion stage); the decoder gives the reconstructions the paper shows.
//!
//! ```text
//! rgb [B, 3, 128, 128]
//!  encoder.conv1  conv 3 -> 16,   k4 s2 p1, ReLU  -> [B, 16, 64, 64]
//!  encoder.conv2  conv 16 -> 32,  k4 s2 p1, ReLU  -> [B, 32, 32, 32]
//!  encoder.conv3  conv 32 -> 64,  k4 s2 p1, ReLU  -> [B, 64, 16, 16]
//!  encoder.conv4  conv 64 -> 128, k4 s2 p1, ReLU  -> [B, 128, 8, 8]
//!  flatten                                         -> [B, 8192]
//!  encoder.fc     linear 8192 -> 64 (no activation) -> [B, 64]   embedding
//!  decoder.fc     linear 64 -> 8192, ReLU, reshape  -> [B, 128, 8, 8]
//!  decoder.deconv1  conv_transpose 128 -> 64, k4 s2 p1, ReLU -> [B, 64, 16, 16]
//!  decoder.deconv2  conv_transpose 64 -> 32,  ReLU           -> [B, 32, 32, 32]
//!  decoder.deconv3  conv_transpose 32 -> 16,  ReLU           -> [B, 16, 64, 64]
//!  decoder.deconv4  conv_transpose 16 -> C (logits)          -> [B, C, 128, 128]
//! ```
//!
//! The embedding is linear (no activation): it is a bottleneck the decoder must
//! reconstruct from, and the fusion heads downstream see its full range and sign;
//! a tanh or ReLU there would saturate or zero out half of it.
//!
//! Weight layouts are PyTorch's: conv `[out, in, k, k]`, transposed conv
//! `[in, out, k, k]`, linear `[out, in]`; names follow `vb.pp(...)`, so a
//! PyTorch module with attributes `encoder.conv1` ... loads the file strictly.

use candle_core::{bail, Module, Result, Tensor};
use candle_nn::{
    conv2d, conv_transpose2d, linear, Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig,
    Linear, VarBuilder,
};
use serde::{Deserialize, Serialize};

use crate::ops::{
    conv2d_layer, conv_transpose2d_layer, dense_layer, detach_conv2d, detach_conv_transpose2d,
    detach_linear, Kernels,
};

/// The conv geometry of every layer: kernel 4, stride 2, padding 1.
pub(crate) const KERNEL: usize = 4;
pub(crate) const STRIDE: usize = 2;
pub(crate) const PADDING: usize = 1;
/// Encoder convs whose activation statistics [`SegNet::embed_with_appearance`] returns.
pub const APPEARANCE_LAYERS: usize = 2;

/// Sizes of the segmentation net; the defaults are the paper's (docs/models.md).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SegNetConfig {
    /// Input channels (RGB).
    pub in_channels: usize,
    /// Side of the square input image; divisible by 2^len(channels).
    pub image_size: usize,
    /// Output channels of the encoder convs (k4 s2 p1 each halves the side).
    /// The decoder mirrors them.
    pub channels: Vec<usize>,
    /// D, the latent semantic embedding size.
    pub embedding_dim: usize,
    /// Number of remapped training classes (8 with the default label remap).
    pub n_classes: usize,
    /// Convolution kernels: `"fused"` (the project's CPU ops, default) or
    /// `"candle"` (candle's stock ops). Same weights, same results to ~1e-6.
    pub kernels: Kernels,
}

impl Default for SegNetConfig {
    fn default() -> Self {
        Self {
            in_channels: 3,
            image_size: 128,
            channels: vec![16, 32, 64, 128],
            embedding_dim: 64,
            n_classes: 8,
            kernels: Kernels::default(),
        }
    }
}

impl SegNetConfig {
    /// Side of the encoder's last feature map (8 by default).
    pub fn bottleneck_side(&self) -> Result<usize> {
        let n = self.channels.len();
        if n == 0 || n > 16 {
            bail!("seg net: channels must list 1 to 16 conv layers, got {n}")
        }
        let div = 1usize << n;
        if self.image_size == 0 || !self.image_size.is_multiple_of(div) {
            bail!(
                "seg net: image_size {} must be a positive multiple of 2^{n} = {div}",
                self.image_size
            )
        }
        Ok(self.image_size / div)
    }

    fn validate(&self) -> Result<usize> {
        let side = self.bottleneck_side()?;
        if self.in_channels == 0
            || self.embedding_dim == 0
            || self.n_classes == 0
            || self.channels.contains(&0)
        {
            bail!("seg net: every size must be positive, got {self:?}")
        }
        Ok(side)
    }
}

/// The encoder-decoder.
#[derive(Debug, Clone)]
pub struct SegNet {
    pub(crate) convs: Vec<Conv2d>,
    pub(crate) enc_fc: Linear,
    pub(crate) dec_fc: Linear,
    pub(crate) deconvs: Vec<ConvTranspose2d>,
    /// `[C_last, side, side]` of the bottleneck feature map.
    bottleneck: (usize, usize),
    pub(crate) in_channels: usize,
    pub(crate) image_size: usize,
    embedding_dim: usize,
    pub(crate) kernels: Kernels,
}

impl SegNet {
    /// Builds the net; tensors `encoder.conv{1..4}.*`, `encoder.fc.*`,
    /// `decoder.fc.*`, `decoder.deconv{1..4}.*`.
    pub fn new(cfg: &SegNetConfig, vb: VarBuilder) -> Result<Self> {
        let side = cfg.validate()?;
        let conv_cfg = Conv2dConfig {
            padding: PADDING,
            stride: STRIDE,
            ..Default::default()
        };
        let deconv_cfg = ConvTranspose2dConfig {
            padding: PADDING,
            stride: STRIDE,
            ..Default::default()
        };
        let enc = vb.pp("encoder");
        let dec = vb.pp("decoder");
        let mut convs = Vec::with_capacity(cfg.channels.len());
        let mut c_in = cfg.in_channels;
        for (i, &c_out) in cfg.channels.iter().enumerate() {
            convs.push(conv2d(
                c_in,
                c_out,
                KERNEL,
                conv_cfg,
                enc.pp(format!("conv{}", i + 1)),
            )?);
            c_in = c_out;
        }
        let c_last = c_in;
        let flat = c_last * side * side;
        let enc_fc = linear(flat, cfg.embedding_dim, enc.pp("fc"))?;
        let dec_fc = linear(cfg.embedding_dim, flat, dec.pp("fc"))?;
        // Mirror: 128 -> 64 -> 32 -> 16 -> n_classes.
        let mut outs: Vec<usize> = cfg.channels.iter().rev().skip(1).copied().collect();
        outs.push(cfg.n_classes);
        let mut deconvs = Vec::with_capacity(outs.len());
        let mut c_in = c_last;
        for (i, &c_out) in outs.iter().enumerate() {
            deconvs.push(conv_transpose2d(
                c_in,
                c_out,
                KERNEL,
                deconv_cfg,
                dec.pp(format!("deconv{}", i + 1)),
            )?);
            c_in = c_out;
        }
        Ok(Self {
            convs,
            enc_fc,
            dec_fc,
            deconvs,
            bottleneck: (c_last, side),
            in_channels: cfg.in_channels,
            image_size: cfg.image_size,
            embedding_dim: cfg.embedding_dim,
            kernels: cfg.kernels,
        })
    }

    /// A copy whose weights are detached: its forward records no autograd
    /// graph (inference). It shares the weights' storage.
    pub fn detached(&self) -> Self {
        Self {
            convs: self.convs.iter().map(detach_conv2d).collect(),
            enc_fc: detach_linear(&self.enc_fc),
            dec_fc: detach_linear(&self.dec_fc),
            deconvs: self.deconvs.iter().map(detach_conv_transpose2d).collect(),
            ..self.clone()
        }
    }

    /// The convolution kernels this net was built with.
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// `conv{i}` + ReLU.
    fn conv(&self, i: usize, x: &Tensor) -> Result<Tensor> {
        conv2d_layer(&self.convs[i], x, true, self.kernels)
    }

    /// `deconv{i}`, + ReLU except after the last.
    fn deconv(&self, i: usize, x: &Tensor) -> Result<Tensor> {
        let relu = i + 1 < self.deconvs.len();
        conv_transpose2d_layer(&self.deconvs[i], x, relu, self.kernels)
    }

    pub(crate) fn check_input(&self, x: &Tensor) -> Result<()> {
        let (_, c, h, w) = x.dims4()?;
        if c != self.in_channels || h != self.image_size || w != self.image_size {
            bail!(
                "seg net: expected input [B, {c0}, {s}, {s}], got {:?}",
                x.dims(),
                c0 = self.in_channels,
                s = self.image_size
            )
        }
        Ok(())
    }

    /// The encoder's last layer (8192 -> 64), through [`dense_layer`] (the
    /// same bits on every CPU with the fused kernels).
    fn enc_linear(&self, x: &Tensor) -> Result<Tensor> {
        dense_layer(&self.enc_fc, x, self.kernels)
    }

    /// The decoder's first layer (64 -> 8192); see [`SegNet::enc_linear`].
    fn dec_linear(&self, z: &Tensor) -> Result<Tensor> {
        dense_layer(&self.dec_fc, z, self.kernels)
    }

    /// Encoder: `[B, 3, 128, 128] -> [B, 64]` latent semantic embedding.
    pub fn encode(&self, x: &Tensor) -> Result<Tensor> {
        self.enc_linear(&self.encoder_convs(x)?) // [B, 8192] -> [B, 64]
    }

    /// [`SegNet::encode`] with the last linear layer applied one sample at a
    /// time, so that a sample's embedding has the same bits in any batch:
    /// `gemm` picks other kernels for batches of 1-4 rows than for larger
    /// ones, which moved a batch-1 embedding by up to 1.4e-6 (steer by up
    /// to 1.3e-5) from the same sample's in a batch of 32. The frozen-feature
    /// paths use it (fusion-train's feature cache, evaluate, the policy
    /// server), so a frame served alone steers as it does in evaluate's batches.
    pub fn embed(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.encoder_convs(x)?; // [B, 8192]
        let rows = (0..x.dim(0)?)
            .map(|i| self.enc_linear(&x.narrow(0, i, 1)?)) // [1, 8192] -> [1, 64]
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&rows, 0) // [B, 64]
    }

    /// [`SegNet::embed`] (the same bits) plus the *appearance statistics*
    /// of the first [`APPEARANCE_LAYERS`] convs: per channel the spatial mean
    /// and standard deviation of its activation (after ReLU), `[B, 2 * (c1 +
    /// c2)]` (96 with the paper's channels), ordered conv1 means, conv1 stds,
    /// conv2 means, conv2 stds. The early layers respond to lighting,
    /// contrast and colour, which the 64-d embedding, trained for semantics,
    /// may discard (the RGB health probe of `models::health`, after Lee et
    /// al. 2018).
    pub fn embed_with_appearance(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let mut stats = Vec::with_capacity(2 * APPEARANCE_LAYERS);
        let flat = self.encoder_convs_with(x, |i, h| {
            if i < APPEARANCE_LAYERS {
                let h = h.flatten_from(2)?; // [B, c, s*s]
                let mean = h.mean_keepdim(2)?; // [B, c, 1]
                let std = h.broadcast_sub(&mean)?.sqr()?.mean(2)?.sqrt()?; // [B, c]
                stats.push(mean.squeeze(2)?);
                stats.push(std);
            }
            Ok(())
        })?;
        if stats.len() != 2 * APPEARANCE_LAYERS {
            bail!("seg net: the appearance statistics need {APPEARANCE_LAYERS} encoder convs")
        }
        let rows = (0..flat.dim(0)?)
            .map(|i| self.enc_linear(&flat.narrow(0, i, 1)?))
            .collect::<Result<Vec<_>>>()?;
        Ok((Tensor::cat(&rows, 0)?, Tensor::cat(&stats, 1)?))
    }

    /// The encoder's convolutions, flattened: `[B, 3, 128, 128] -> [B, 8192]`.
    fn encoder_convs(&self, x: &Tensor) -> Result<Tensor> {
        self.encoder_convs_with(x, |_, _| Ok(()))
    }

    /// [`SegNet::encoder_convs`], handing each conv's output to `visit`.
    fn encoder_convs_with(
        &self,
        x: &Tensor,
        mut visit: impl FnMut(usize, &Tensor) -> Result<()>,
    ) -> Result<Tensor> {
        self.check_input(x)?;
        let mut x = x.clone();
        for i in 0..self.convs.len() {
            x = self.conv(i, &x)?; // [B, c, s, s] -> [B, 2c, s/2, s/2]
            visit(i, &x)?;
        }
        x.flatten_from(1) // [B, 128, 8, 8] -> [B, 8192]
    }

    /// Decoder: `[B, 64] -> [B, C, 128, 128]` class logits.
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        let (b, d) = z.dims2()?;
        if d != self.embedding_dim {
            bail!(
                "seg net: expected embedding [B, {}], got {:?}",
                self.embedding_dim,
                z.dims()
            )
        }
        let (c, s) = self.bottleneck;
        let mut x = self.dec_linear(z)?.relu()?; // [B, 64] -> [B, 8192]
        x = x.reshape((b, c, s, s))?; // -> [B, 128, 8, 8]
        for i in 0..self.deconvs.len() {
            x = self.deconv(i, &x)?; // [B, c, s, s] -> [B, c/2, 2s, 2s]
        }
        Ok(x) // [B, C, 128, 128]
    }

    /// Every layer's output in order (after its activation), for shape tests:
    /// conv1..convN, flatten, embedding, decoder.fc, reshape, deconv1..deconvN.
    pub fn trace(&self, x: &Tensor) -> Result<Vec<(String, Tensor)>> {
        self.check_input(x)?;
        let mut out = Vec::new();
        let mut h = x.clone();
        for i in 0..self.convs.len() {
            h = self.conv(i, &h)?;
            out.push((format!("conv{}", i + 1), h.clone()));
        }
        let f = h.flatten_from(1)?;
        out.push(("flatten".into(), f.clone()));
        let z = self.enc_linear(&f)?;
        out.push(("embedding".into(), z.clone()));
        let (c, s) = self.bottleneck;
        let d = self.dec_linear(&z)?.relu()?;
        out.push(("decoder.fc".into(), d.clone()));
        let mut d = d.reshape((z.dim(0)?, c, s, s))?;
        out.push(("reshape".into(), d.clone()));
        for i in 0..self.deconvs.len() {
            d = self.deconv(i, &d)?;
            out.push((format!("deconv{}", i + 1), d.clone()));
        }
        Ok(out)
    }
}

impl Module for SegNet {
    /// `[B, 3, 128, 128] -> [B, C, 128, 128]` logits.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.decode(&self.encode(x)?)
    }
}
