//! A dataset decoded once into memory, and batches assembled from it into
//! reused buffers (no per-sample tensors).
//!
//! Layouts (sample `i` of `n`, side `s` = 128):
//!
//! ```text
//! rgb     u8  [n, 3, s, s]   CHW, as stored in the PNG (0-255); the net sees value / 255
//! labels  u8  [n, s, s]      remapped training classes (data::LabelRemap)
//! depth   f32 [n, s, s]      min(metres, max_depth_m) / max_depth_m, in [0, 1]
//! steer   f32 [n]            the expert's steering label
//! ```
//!
//! A blank sensor (the paper's failed sensor) is all zeros in the net's input
//! space: RGB 0 and depth 0.
//!
//! PNGs are decoded in parallel with rayon; the first bad image stops the
//! load with its error (naming the file).

use candle_core::{Device, Tensor};
use rayon::prelude::*;

use crate::data::{Dataset, LabelRemap};
use crate::error::{Error, Result};

/// Which images to decode.
#[derive(Debug, Clone, Copy)]
pub struct Wanted<'a> {
    pub rgb: bool,
    /// Decode semantic PNGs and remap them with this table.
    pub labels: Option<&'a LabelRemap>,
    /// Decode depth PNGs, clipped and scaled by this many metres.
    pub depth_max_m: Option<f32>,
}

/// A decoded dataset (see the module docs for layouts).
#[derive(Debug, Clone)]
pub struct Images {
    pub side: usize,
    pub n: usize,
    pub rgb: Vec<u8>,
    pub labels: Vec<u8>,
    pub depth: Vec<f32>,
    pub steer: Vec<f32>,
    /// Episode index (into `Dataset::episodes`) of each sample.
    pub episode: Vec<usize>,
}

/// Refuses a dataset whose camera is not `side` x `side`; the error names
/// `dataset.json` and its `camera` field.
pub fn check_image_size(ds: &Dataset, side: usize) -> Result<()> {
    let c = ds.camera();
    if c.width as usize != side || c.height as usize != side {
        return Err(Error::field(
            ds.root().join(crate::data::DATASET_JSON),
            None,
            "camera",
            format!(
                "expected {side}x{side} images, found {}x{}",
                c.width, c.height
            ),
        ));
    }
    Ok(())
}

/// Interleaved RGB (`HWC`) to planar (`CHW`), the layout the nets read.
pub fn hwc_to_chw(hwc: &[u8]) -> Vec<u8> {
    let px = hwc.len() / 3;
    let mut chw = vec![0u8; hwc.len()];
    for (p, rgb) in hwc.chunks_exact(3).enumerate() {
        chw[p] = rgb[0];
        chw[px + p] = rgb[1];
        chw[2 * px + p] = rgb[2];
    }
    chw
}

/// Depth in metres clipped to `[0, max_m]` and scaled to `[0, 1]`: the
/// depth net's input (a blank sensor is all zeros).
pub fn scale_depth(metres: &[f32], max_m: f32) -> Vec<f32> {
    metres.iter().map(|m| m.clamp(0.0, max_m) / max_m).collect()
}

impl Images {
    /// Decodes every sample of `ds` (in `Dataset::samples` order).
    pub fn load(ds: &Dataset, wanted: Wanted<'_>) -> Result<Images> {
        let c = ds.camera();
        let side = c.width as usize;
        if c.height as usize != side {
            return Err(Error::field(
                ds.root().join(crate::data::DATASET_JSON),
                None,
                "camera",
                format!("images must be square, found {}x{}", c.width, c.height),
            ));
        }
        if let Some(remap) = wanted.labels {
            remap.ensure_tag_set(ds.tag_set(), ds.root())?;
        }
        let px = side * side;
        let ids: Vec<_> = ds.samples().collect();
        struct One {
            rgb: Vec<u8>,
            labels: Vec<u8>,
            depth: Vec<f32>,
        }
        let decoded: Vec<Result<One>> = ids
            .par_iter()
            .map(|s| {
                let rgb = if wanted.rgb {
                    hwc_to_chw(&ds.load_rgb(s.episode, s.index)?)
                } else {
                    Vec::new()
                };
                let labels = match wanted.labels {
                    Some(remap) => remap.remap(&ds.load_semantic(s.episode, s.index)?),
                    None => Vec::new(),
                };
                let depth = match wanted.depth_max_m {
                    Some(max) => scale_depth(&ds.load_depth(s.episode, s.index)?, max),
                    None => Vec::new(),
                };
                Ok(One { rgb, labels, depth })
            })
            .collect();
        let n = ids.len();
        let mut out = Images {
            side,
            n,
            rgb: Vec::with_capacity(if wanted.rgb { n * 3 * px } else { 0 }),
            labels: Vec::with_capacity(if wanted.labels.is_some() { n * px } else { 0 }),
            depth: Vec::with_capacity(if wanted.depth_max_m.is_some() {
                n * px
            } else {
                0
            }),
            steer: Vec::with_capacity(n),
            episode: Vec::with_capacity(n),
        };
        for (s, one) in ids.iter().zip(decoded) {
            let one = one?;
            out.rgb.extend_from_slice(&one.rgb);
            out.labels.extend_from_slice(&one.labels);
            out.depth.extend_from_slice(&one.depth);
            let m = ds
                .measurement(*s)
                .ok_or_else(|| Error::invalid(ds.root(), "sample without a measurement"))?;
            out.steer.push(m.steer);
            out.episode.push(s.episode);
        }
        Ok(out)
    }

    /// One simulator frame, preprocessed exactly as a decoded dataset sample
    /// (closed-loop driving feeds the nets through this).
    pub fn from_frame(frame: &fusion_sim::Frame, max_depth_m: f32) -> Images {
        Images {
            side: frame.width as usize,
            n: 1,
            rgb: hwc_to_chw(&frame.rgb),
            labels: Vec::new(),
            depth: scale_depth(&frame.depth_m, max_depth_m),
            steer: vec![0.0],
            episode: vec![0],
        }
    }

    fn px(&self) -> usize {
        self.side * self.side
    }

    /// RGB of samples `idx` as `[B, 3, s, s]` f32 in [0, 1], through `buf`.
    pub fn rgb_batch(&self, idx: &[usize], buf: &mut Vec<f32>, dev: &Device) -> Result<Tensor> {
        let n = 3 * self.px();
        buf.clear();
        for &i in idx {
            buf.extend(
                self.rgb[i * n..(i + 1) * n]
                    .iter()
                    .map(|&v| f32::from(v) / 255.0),
            );
        }
        Ok(Tensor::from_slice(
            buf,
            (idx.len(), 3, self.side, self.side),
            dev,
        )?)
    }

    /// Depth of samples `idx` as `[B, 1, s, s]` f32 in [0, 1], through `buf`.
    pub fn depth_batch(&self, idx: &[usize], buf: &mut Vec<f32>, dev: &Device) -> Result<Tensor> {
        let n = self.px();
        buf.clear();
        for &i in idx {
            buf.extend_from_slice(&self.depth[i * n..(i + 1) * n]);
        }
        Ok(Tensor::from_slice(
            buf,
            (idx.len(), 1, self.side, self.side),
            dev,
        )?)
    }

    /// Classes of samples `idx` as `[B, s, s]` u8, through `buf`.
    pub fn label_batch(&self, idx: &[usize], buf: &mut Vec<u8>, dev: &Device) -> Result<Tensor> {
        let n = self.px();
        buf.clear();
        for &i in idx {
            buf.extend_from_slice(&self.labels[i * n..(i + 1) * n]);
        }
        Ok(Tensor::from_slice(
            buf,
            (idx.len(), self.side, self.side),
            dev,
        )?)
    }

    /// Steering of samples `idx` as `[B, 1]`.
    pub fn steer_batch(&self, idx: &[usize], dev: &Device) -> Result<Tensor> {
        let v: Vec<f32> = idx.iter().map(|&i| self.steer[i]).collect();
        Ok(Tensor::from_vec(v, (idx.len(), 1), dev)?)
    }
}

/// Training and validation samples, split by episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Split {
    /// Sample indices (into `Images`), ascending.
    pub train: Vec<usize>,
    pub val: Vec<usize>,
    /// Ids of the validation episodes, in dataset order.
    pub val_episodes: Vec<String>,
}

/// The validation split of a training stage: by episode, drawn from the
/// loop's split seed on its own stream, so that seg-train, depth-train and
/// every seed of fusion-train hold out the same episodes.
pub fn split_for_training(
    ds: &Dataset,
    images: &Images,
    training: &super::epoch::LoopConfig,
) -> Result<Split> {
    let mut rng = fusion_sim::Rng::derive(training.split_seed(), super::epoch::STREAM_SPLIT);
    split_by_episode(ds, images, training.val_fraction, &mut rng)
}

/// Holds out `round(fraction * episodes)` (at least 1, at most all but one)
/// episodes, chosen by `rng`. Needs at least 2 episodes; the error names the
/// dataset.
pub fn split_by_episode(
    ds: &Dataset,
    images: &Images,
    fraction: f64,
    rng: &mut fusion_sim::Rng,
) -> Result<Split> {
    let n_eps = ds.episodes().len();
    if n_eps < 2 {
        return Err(Error::invalid(
            ds.root(),
            format!("{n_eps} episode(s); a validation split by episode needs at least 2"),
        ));
    }
    let n_val = ((fraction * n_eps as f64).round() as usize).clamp(1, n_eps - 1);
    let mut order: Vec<usize> = (0..n_eps).collect();
    rng.shuffle(&mut order);
    let mut is_val = vec![false; n_eps];
    for &e in &order[..n_val] {
        is_val[e] = true;
    }
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (i, &e) in images.episode.iter().enumerate() {
        if is_val[e] {
            val.push(i)
        } else {
            train.push(i)
        }
    }
    let val_episodes = (0..n_eps)
        .filter(|&e| is_val[e])
        .map(|e| ds.episode(e).id().to_string())
        .collect();
    Ok(Split {
        train,
        val,
        val_episodes,
    })
}
