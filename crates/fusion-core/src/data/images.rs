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
//! [`Images::load_cached`] (what the stages use) reads the dataset's decoded
//! cache (`data::cache`), building it from the PNGs on first use;
//! [`Images::load`] always decodes the PNGs. Both give the same bits. PNGs
//! are decoded in parallel with rayon; the first bad image stops the load
//! with its error (naming the file).

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{Device, Tensor};

use crate::data::cache::{self, CachePolicy, Decoded, Lookup, Parts};
use crate::data::{codec, Dataset, LabelRemap};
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
    let mut chw = vec![0u8; hwc.len()];
    cache::hwc_to_chw_into(hwc, &mut chw);
    chw
}

/// Depth in metres clipped to `[0, max_m]` and scaled to `[0, 1]`: the
/// depth net's input (a blank sensor is all zeros).
pub fn scale_depth(metres: &[f32], max_m: f32) -> Vec<f32> {
    metres.iter().map(|m| m.clamp(0.0, max_m) / max_m).collect()
}

/// [`scale_depth`] in place.
pub fn scale_depth_in_place(depth: &mut [f32], max_m: f32) {
    for m in depth {
        *m = m.clamp(0.0, max_m) / max_m;
    }
}

impl Wanted<'_> {
    fn parts(&self) -> Parts {
        Parts {
            rgb: self.rgb,
            semantic: self.labels.is_some(),
            depth: self.depth_max_m.is_some(),
        }
    }
}

/// Where [`Images::load_cached`] got the pixels from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Source {
    /// Read from this valid cache file.
    Cache(PathBuf),
    /// Decoded from the PNGs, and this cache file written.
    Built(PathBuf),
    /// Decoded from the PNGs, no cache written (off, racy or not writable).
    Decoded,
}

/// How a dataset was loaded: for the stages' log line.
#[derive(Debug, Clone)]
pub struct DataLoad {
    pub source: Source,
    /// Wall time of the whole load (fingerprint, read or decode, write).
    pub seconds: f64,
    /// One-line notes: a stale or damaged cache rebuilt, a cache not written.
    pub notes: Vec<String>,
}

impl DataLoad {
    /// `loaded from <cache> in 0.1 s` / `decoded in 2.0 s (cached in <cache>)`.
    pub fn describe(&self) -> String {
        let s = self.seconds;
        match &self.source {
            Source::Cache(p) => format!("loaded from {} in {s:.2} s", p.display()),
            Source::Built(p) => format!("decoded in {s:.1} s (cached in {})", p.display()),
            Source::Decoded => format!("decoded in {s:.1} s"),
        }
    }
}

fn square_side(ds: &Dataset) -> Result<usize> {
    let c = ds.camera();
    if c.height != c.width {
        return Err(Error::field(
            ds.root().join(crate::data::DATASET_JSON),
            None,
            "camera",
            format!("images must be square, found {}x{}", c.width, c.height),
        ));
    }
    Ok(c.width as usize)
}

impl Images {
    /// Decodes every sample of `ds` (in `Dataset::samples` order) from its
    /// PNGs, only the kinds `wanted`.
    pub fn load(ds: &Dataset, wanted: Wanted<'_>) -> Result<Images> {
        square_side(ds)?;
        if let Some(remap) = wanted.labels {
            remap.ensure_tag_set(ds.tag_set(), ds.root())?;
        }
        Images::from_decoded(ds, cache::decode(ds, wanted.parts())?, wanted)
    }

    /// Like [`load`](Self::load), through the decoded cache of `policy`: a
    /// valid cache is read (only the kinds `wanted`); a missing, stale or
    /// damaged one is rebuilt from the PNGs (all kinds, so that every stage
    /// can use it) and written atomically. Where no cache can be written
    /// (read-only folder, files changed in the last seconds) it decodes just
    /// the kinds wanted and says why in [`DataLoad::notes`]. Bad PNGs are
    /// errors as with `load`.
    pub fn load_cached(
        ds: &Dataset,
        wanted: Wanted<'_>,
        policy: &CachePolicy,
    ) -> Result<(Images, DataLoad)> {
        let t0 = Instant::now();
        square_side(ds)?;
        if let Some(remap) = wanted.labels {
            remap.ensure_tag_set(ds.tag_set(), ds.root())?;
        }
        let mut notes = Vec::new();
        let done = |images: Images, source: Source, notes: Vec<String>| {
            let seconds = t0.elapsed().as_secs_f64();
            Ok((
                images,
                DataLoad {
                    source,
                    seconds,
                    notes,
                },
            ))
        };
        let decode_only = |notes| -> Result<(Images, DataLoad)> {
            let images = Images::from_decoded(ds, cache::decode(ds, wanted.parts())?, wanted)?;
            done(images, Source::Decoded, notes)
        };
        let Some(path) = policy.path_for(ds) else {
            return decode_only(notes);
        };
        let fp = cache::fingerprint(ds)?;
        match cache::read(&path, ds, &fp, wanted.parts()) {
            Ok(Lookup::Hit(d)) => {
                let images = Images::from_decoded(ds, d, wanted)?;
                return done(images, Source::Cache(path), notes);
            }
            Ok(Lookup::Missing) => {}
            Ok(Lookup::Stale(why)) => {
                notes.push(format!("{}: stale ({why}); rebuilding it", path.display()))
            }
            Err(e) => notes.push(format!("{e}; rebuilding it")),
        }
        if fp.racy {
            notes.push(format!(
                "{}: files changed less than {} s ago; decoding without caching",
                ds.root().display(),
                cache::RACY_S
            ));
            return decode_only(notes);
        }
        if let Err(e) = path.parent().map_or(Ok(()), cache::writable) {
            notes.push(format!(
                "{e}; cannot write the decoded cache, decoding the PNGs (set {} to a writable folder)",
                cache::ENV_CACHE_DIR
            ));
            return decode_only(notes);
        }
        let all = cache::decode(ds, Parts::ALL)?;
        let source = match cache::write(&path, ds, &fp, &all) {
            Ok(()) => Source::Built(path),
            Err(e) => {
                notes.push(format!("{e}; decoded cache not written"));
                Source::Decoded
            }
        };
        done(Images::from_decoded(ds, all, wanted)?, source, notes)
    }

    /// The steer and episodes of `ds` with no pixels (no file read): for a
    /// run whose inputs were computed from the pixels before, such as a
    /// fusion head on a stored feature bank.
    pub fn without_pixels(ds: &Dataset) -> Result<Images> {
        let side = square_side(ds)?;
        let none = Decoded {
            n: ds.len(),
            width: side,
            height: side,
            rgb: Vec::new(),
            semantic: Vec::new(),
            depth_m: Vec::new(),
        };
        let wanted = Wanted {
            rgb: false,
            labels: None,
            depth_max_m: None,
        };
        Images::from_decoded(ds, none, wanted)
    }

    /// The stage's view of decoded images: RGB moved as is, tags remapped
    /// and depth clipped and scaled in place (the same arithmetic as
    /// [`scale_depth`]); kinds not `wanted` are dropped.
    pub fn from_decoded(ds: &Dataset, d: Decoded, wanted: Wanted<'_>) -> Result<Images> {
        let side = square_side(ds)?;
        let px = side * side;
        let n = ds.len();
        let bad = || Error::Compute("decoded images do not match the dataset".into());
        if d.n != n || d.width != side || d.height != side {
            return Err(bad());
        }
        let rgb = if wanted.rgb { d.rgb } else { Vec::new() };
        let labels = match wanted.labels {
            Some(remap) => {
                let mut tags = d.semantic;
                remap.remap_in_place(&mut tags);
                tags
            }
            None => Vec::new(),
        };
        let depth = match wanted.depth_max_m {
            Some(max) => {
                let mut depth = d.depth_m;
                scale_depth_in_place(&mut depth, max);
                depth
            }
            None => Vec::new(),
        };
        let lens = [
            (wanted.rgb, rgb.len(), 3 * px),
            (wanted.labels.is_some(), labels.len(), px),
            (wanted.depth_max_m.is_some(), depth.len(), px),
        ];
        if lens.iter().any(|&(on, len, per)| on && len != n * per) {
            return Err(bad());
        }
        let mut steer = Vec::with_capacity(n);
        let mut episode = Vec::with_capacity(n);
        for s in ds.samples() {
            let m = ds
                .measurement(s)
                .ok_or_else(|| Error::invalid(ds.root(), "sample without a measurement"))?;
            steer.push(m.steer);
            episode.push(s.episode);
        }
        Ok(Images {
            side,
            n,
            rgb,
            labels,
            depth,
            steer,
            episode,
        })
    }

    /// One simulator frame, preprocessed exactly as a decoded dataset sample
    /// (closed-loop driving feeds the nets through this). Depth goes through
    /// the 24-bit code a recorded frame (and a served CARLA frame) carries, so
    /// the nets see the values they were trained on, and a drive through the
    /// policy server steers with the same bits as one in evaluate.
    pub fn from_frame(frame: &fusion_sim::Frame, max_depth_m: f32) -> Images {
        let recorded_depth: Vec<f32> = frame
            .depth_m
            .iter()
            .map(|&d| codec::decode_depth_pixel(codec::encode_depth_pixel(d)))
            .collect();
        Images {
            side: frame.width as usize,
            n: 1,
            rgb: hwc_to_chw(&frame.rgb),
            labels: Vec::new(),
            depth: scale_depth(&recorded_depth, max_depth_m),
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
