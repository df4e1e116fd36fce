//! The frozen producers' outputs for clean, blank *and corrupted* inputs,
//! computed once (issue 13). [`crate::features::cache`] holds a sample's own
//! features and one blank row per sensor; a corrupted RGB image, however,
//! changes what the frozen seg encoder returns, so each (sample, corruption
//! draw) must pass through the producers once. The bank holds, per sensor,
//! one table of rows:
//!
//! ```text
//! rows 0 .. n               every sample, clean
//! row  n                    the blank input (all zeros)
//! rows n+1+s*n .. n+1+(s+1)*n   slot s: every sample under the slot's corruption
//! ```
//!
//! A slot is one corruption draw per sample: training has
//! `corruption_variants` slots per configured kind (severities drawn from the
//! kind's range with a generator derived from the seed, the slot and the
//! sample, so a run is reproducible and independent of batching), the
//! evaluation catalogue one slot per failure at a fixed severity. Each row
//! carries the sensor's features and, when asked for, its *probes*
//! ([`crate::models::health`]): the seg decoder's mean per-pixel entropy for
//! RGB, the invalid and far-plane fractions for depth. Training then picks
//! rows ([`Pick`]) as the paper's injection does, and the head never waits
//! for a frozen network. A frozen depth frame is no new row: it is another
//! frame's clean row.

use candle_core::{Device, Tensor};
use fusion_sim::Rng;
use rayon::prelude::*;

use super::cache::column_stats;
use crate::data::Images;
use crate::error::{Error, Result};
use crate::models::fusion::InputStats;
use crate::models::health::{depth_probes, DEPTH_PROBES, RGB_PROBES};
use crate::models::{DepthNet, SegNet};
use crate::train::corruption::{apply_depth, apply_rgb, DepthOp, RgbOp};

/// One sensor's rows: features and probes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SensorRows {
    pub dim: usize,
    pub probe_dim: usize,
    pub values: Vec<f32>,
    pub probes: Vec<f32>,
}

impl SensorRows {
    pub fn len(&self) -> usize {
        self.values.len() / self.dim.max(1)
    }

    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    pub fn row(&self, r: usize) -> &[f32] {
        &self.values[r * self.dim..(r + 1) * self.dim]
    }

    pub fn probe(&self, r: usize) -> &[f32] {
        &self.probes[r * self.probe_dim..(r + 1) * self.probe_dim]
    }
}

/// How one slot corrupts a sample: the operation of its draw, from the
/// sample's own generator.
pub type RgbDraw = Box<dyn Fn(&mut Rng) -> RgbOp + Sync>;
pub type DepthDraw = Box<dyn Fn(&mut Rng) -> DepthOp + Sync>;

/// A corruption slot: every sample under one draw of a corruption.
pub struct Slot<D> {
    pub name: String,
    /// Seed of the slot; sample `i` draws from `Rng::derive(seed, i)`.
    pub seed: u64,
    pub draw: D,
}

/// Which row a head input comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pick {
    /// Sample `i`, clean.
    Sample(usize),
    /// The blank sensor.
    Blank,
    /// Sample `i` (second) under slot `s` (first).
    Slot(usize, usize),
}

/// Head inputs of a batch.
#[derive(Debug, Clone)]
pub struct HeadInputs {
    /// `[B, 5]` depth features.
    pub depth: Tensor,
    /// `[B, 64]` seg embedding.
    pub embedding: Tensor,
    /// `[B, RGB_PROBES + 2]`: seg entropy, appearance statistics, depth
    /// invalid and far fractions (when the bank has probes).
    pub probes: Option<Tensor>,
}

/// Clean, blank and corrupted rows of both sensors (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct SensorBank {
    pub n: usize,
    pub depth: SensorRows,
    pub rgb: SensorRows,
    pub rgb_slots: Vec<String>,
    pub depth_slots: Vec<String>,
    /// The seg decoder's class of every pixel of every clean sample
    /// (`[n, side * side]`, [`decoder_classes`] of the decoder pass that
    /// gave the entropy probe), when built with [`Producers::classes`];
    /// empty otherwise. Never stored: evaluate's segmentation scores use
    /// them instead of decoding the clean rows a second time.
    pub classes: Vec<u8>,
}

/// The frozen producers and what to compute with them.
#[derive(Clone, Copy)]
pub struct Producers<'a> {
    pub seg: &'a SegNet,
    pub depth: &'a DepthNet,
    /// Also compute the probes (the seg decoder runs on every RGB row).
    pub probes: bool,
    /// `seg`'s decoder holds trained weights, so probes can be computed.
    pub decoder: bool,
    /// Also keep the decoder's classes of the clean rows
    /// ([`SensorBank::classes`]); only where the probes are computed (their
    /// decoder pass gives them), and not for clean rows taken from a stored
    /// bank.
    pub classes: bool,
    pub max_depth_m: f32,
    pub batch: usize,
}

impl Producers<'_> {
    /// RGB rows of `images` (u8 CHW each, already corrupted); with the
    /// probes, `classes` (when given) gets each image's decoder classes.
    fn rgb_rows(
        &self,
        images: &[Vec<u8>],
        side: usize,
        out: &mut SensorRows,
        mut classes: Option<&mut Vec<u8>>,
    ) -> Result<()> {
        let dev = Device::Cpu;
        let mut buf = Vec::new();
        for chunk in images.chunks(self.batch.max(1)) {
            buf.clear();
            for im in chunk {
                buf.extend(im.iter().map(|&v| f32::from(v) / 255.0));
            }
            let x = Tensor::from_slice(&buf, (chunk.len(), 3, side, side), &dev)?;
            let e = if self.probes {
                let (e, q) = rgb_probes_with(self.seg, &x, classes.as_deref_mut())?;
                out.probes.extend(q);
                e
            } else {
                self.seg.embed(&x)?.detach() // [B, 64], as features::cache
            };
            out.dim = e.dim(1)?;
            out.values.extend(e.flatten_all()?.to_vec1::<f32>()?);
        }
        out.probe_dim = if self.probes { RGB_PROBES } else { 0 };
        Ok(())
    }

    /// Depth rows of `maps` (scaled, already corrupted).
    fn depth_rows(&self, maps: &[Vec<f32>], side: usize, out: &mut SensorRows) -> Result<()> {
        let dev = Device::Cpu;
        let mut buf = Vec::new();
        for chunk in maps.chunks(self.batch.max(1)) {
            buf.clear();
            for m in chunk {
                buf.extend_from_slice(m);
                if self.probes {
                    out.probes.extend(depth_probes(m));
                }
            }
            let x = Tensor::from_slice(&buf, (chunk.len(), 1, side, side), &dev)?;
            let f = self.depth.features(&x)?.detach(); // [B, 5]
            out.dim = f.dim(1)?;
            out.values.extend(f.flatten_all()?.to_vec1::<f32>()?);
        }
        out.probe_dim = if self.probes { DEPTH_PROBES } else { 0 };
        Ok(())
    }
}

/// The seg embedding `[B, 64]` of RGB batch `x` (the bits of
/// [`SegNet::embed`]) and its health probes, `RGB_PROBES` per row,
/// row-major: the decoder's mean per-pixel entropy, then the encoder's
/// appearance statistics ([`SegNet::embed_with_appearance`]). The one
/// definition of the RGB probes, for the bank, the policy server and the
/// bench.
pub fn rgb_probes(seg: &SegNet, x: &Tensor) -> Result<(Tensor, Vec<f32>)> {
    rgb_probes_with(seg, x, None)
}

/// [`rgb_probes`]; `classes`, when given, gets the [`decoder_classes`] of
/// the entropy probe's decoder pass (`[B, H * W]` appended).
fn rgb_probes_with(
    seg: &SegNet,
    x: &Tensor,
    classes: Option<&mut Vec<u8>>,
) -> Result<(Tensor, Vec<f32>)> {
    let (e, stats) = seg.embed_with_appearance(x)?;
    let e = e.detach();
    let stats = stats.detach();
    let b = e.dim(0)?;
    if stats.dims() != [b, RGB_PROBES - 1] {
        return Err(Error::Compute(format!(
            "the RGB health probe needs appearance statistics [B, {}] (seg channels 16 and 32 in the first two convs), got {:?}",
            RGB_PROBES - 1,
            stats.dims()
        )));
    }
    // [B, C, H, W] -> [B]: models::health::mean_entropy in one pass, with a
    // vectorised exp (ops::entropy).
    let logits = seg.decode(&e)?.detach();
    let entropy = crate::ops::entropy::mean_entropy(&logits)?;
    if let Some(classes) = classes {
        classes.extend(decoder_classes(&logits)?);
    }
    let stats = stats.to_vec2::<f32>()?;
    let mut q = Vec::with_capacity(b * RGB_PROBES);
    for (h, s) in entropy.iter().zip(&stats) {
        q.push(*h);
        q.extend_from_slice(s);
    }
    Ok((e, q))
}

/// The seg decoder's class of every pixel of f32 `logits` `[B, C, H, W]`:
/// `[B * H * W]`, sample-major, the first largest logit's class (NaN is
/// never taken over a number): candle's `argmax(1)` to `u8`, bit for bit
/// (`tests/ops.rs`), without its strided single-threaded fold. Samples run
/// in parallel.
pub fn decoder_classes(logits: &Tensor) -> Result<Vec<u8>> {
    let (b, c, h, w) = logits.dims4()?;
    let px = h * w;
    if c == 0 || c > 256 {
        return Err(Error::Compute(format!(
            "decoder classes: {c} classes (1-256 fit a u8)"
        )));
    }
    let logits = logits.contiguous()?;
    let mut out = vec![0u8; b * px];
    crate::ops::cpu::with_f32_slices(&[&logits], "decoder_classes", |s| {
        out.par_chunks_mut(px.max(1))
            .zip(s[0].par_chunks(c * px.max(1)))
            .for_each(|(dst, x)| {
                let mut best = x[..px].to_vec();
                for k in 1..c {
                    let plane = &x[k * px..(k + 1) * px];
                    for ((m, class), &v) in best.iter_mut().zip(dst.iter_mut()).zip(plane) {
                        if *m < v {
                            *m = v;
                            *class = k as u8;
                        }
                    }
                }
            });
    })?;
    Ok(out)
}

/// The head's probe input `[B, RGB_PROBES + DEPTH_PROBES]` of `rows`, one
/// `(RGB probes, depth probes)` pair per row: the RGB probes, then the depth
/// probes. The one layout of a probe row, for the bank, the policy server
/// and the bench.
pub fn probe_rows<'a>(
    rows: impl IntoIterator<Item = (&'a [f32], &'a [f32])>,
    dev: &Device,
) -> Result<Tensor> {
    let mut q = Vec::new();
    let mut b = 0;
    for (rgb, depth) in rows {
        if rgb.len() != RGB_PROBES || depth.len() != DEPTH_PROBES {
            return Err(Error::Compute(format!(
                "a probe row needs {RGB_PROBES} RGB and {DEPTH_PROBES} depth probes, got {} and {}",
                rgb.len(),
                depth.len()
            )));
        }
        q.extend_from_slice(rgb);
        q.extend_from_slice(depth);
        b += 1;
    }
    Ok(Tensor::from_vec(q, (b, RGB_PROBES + DEPTH_PROBES), dev)?)
}

/// Samples per step of the corrupted-image pipeline (bounds memory: the
/// corrupted images of one step are held at once).
const STEP: usize = 512;

/// Runs the producers over every sample of `images` clean, blank and under
/// every slot. `images` must hold RGB and depth.
pub fn build(
    p: &Producers<'_>,
    images: &Images,
    rgb_slots: &[Slot<RgbDraw>],
    depth_slots: &[Slot<DepthDraw>],
) -> Result<SensorBank> {
    build_on(p, images, None, rgb_slots, depth_slots)
}

/// [`build`], taking the clean and blank rows (rows `0 ..= n`) from `clean`
/// when given: a bank of the same images, producers and batch with no slots
/// (the one the heads without corruptions use), whose rows are those that
/// [`build`] would compute, bit for bit, since every row is computed in the
/// same batches. If `clean` lacks the RGB probes `p` asks for, its RGB rows
/// are encoded again (the appearance statistics need the encoder's
/// activations); missing depth probes come from the maps; probes it has that
/// `p` does not ask for are dropped.
pub fn build_on(
    p: &Producers<'_>,
    images: &Images,
    clean: Option<SensorBank>,
    rgb_slots: &[Slot<RgbDraw>],
    depth_slots: &[Slot<DepthDraw>],
) -> Result<SensorBank> {
    let side = images.side;
    let px = side * side;
    let n = images.n;
    if images.rgb.len() != n * 3 * px || images.depth.len() != n * px {
        return Err(Error::Compute(
            "feature extraction needs decoded RGB and depth".into(),
        ));
    }
    let rgb_of = |i: usize| images.rgb[i * 3 * px..(i + 1) * 3 * px].to_vec();
    let depth_of = |i: usize| images.depth[i * px..(i + 1) * px].to_vec();
    let all: Vec<usize> = (0..n).collect();
    // A whole number of batches per step: the same batches as
    // `extract_features`, so clean rows are bit-identical to its cache.
    let step_len = p.batch.max(1) * (STEP / p.batch.max(1)).max(1);
    let mut classes = Vec::new();
    let (mut rgb, mut depth) = match clean {
        Some(c) => clean_rows_of(p, images, c, step_len)?,
        None => (
            clean_rgb_rows(p, images, step_len, p.classes.then_some(&mut classes))?,
            clean_depth_rows(p, images, step_len)?,
        ),
    };
    for slot in rgb_slots {
        for step in all.chunks(step_len) {
            let ims: Vec<Vec<u8>> = step
                .par_iter()
                .map(|&i| {
                    let mut rng = Rng::derive(slot.seed, i as u64);
                    let op = (slot.draw)(&mut rng);
                    let mut im = rgb_of(i);
                    apply_rgb(
                        &op,
                        &mut im,
                        &images.depth[i * px..(i + 1) * px],
                        side,
                        p.max_depth_m,
                        &mut rng,
                    );
                    im
                })
                .collect();
            p.rgb_rows(&ims, side, &mut rgb, None)?;
        }
    }
    for slot in depth_slots {
        for step in all.chunks(step_len) {
            let maps: Vec<Vec<f32>> = step
                .par_iter()
                .map(|&i| {
                    let mut rng = Rng::derive(slot.seed, i as u64);
                    let op = (slot.draw)(&mut rng);
                    let mut m = depth_of(i);
                    apply_depth(&op, &mut m, side, &mut rng);
                    m
                })
                .collect();
            p.depth_rows(&maps, side, &mut depth)?;
        }
    }
    Ok(SensorBank {
        n,
        depth,
        rgb,
        rgb_slots: rgb_slots.iter().map(|s| s.name.clone()).collect(),
        depth_slots: depth_slots.iter().map(|s| s.name.clone()).collect(),
        classes,
    })
}

/// RGB rows of every clean sample, then the blank row alone, in steps of
/// `step_len` samples (whole batches): [`build`]'s batches. With the
/// probes, `classes` (when given) gets the clean samples' decoder classes.
fn clean_rgb_rows(
    p: &Producers<'_>,
    images: &Images,
    step_len: usize,
    mut classes: Option<&mut Vec<u8>>,
) -> Result<SensorRows> {
    let px = images.side * images.side;
    let mut rgb = SensorRows::default();
    let all: Vec<usize> = (0..images.n).collect();
    for step in all.chunks(step_len) {
        let ims: Vec<Vec<u8>> = step
            .iter()
            .map(|&i| images.rgb[i * 3 * px..(i + 1) * 3 * px].to_vec())
            .collect();
        p.rgb_rows(&ims, images.side, &mut rgb, classes.as_deref_mut())?;
    }
    p.rgb_rows(&[vec![0u8; 3 * px]], images.side, &mut rgb, None)?;
    Ok(rgb)
}

/// Depth rows of every clean sample, then the blank row, as [`clean_rgb_rows`].
fn clean_depth_rows(p: &Producers<'_>, images: &Images, step_len: usize) -> Result<SensorRows> {
    let px = images.side * images.side;
    let mut depth = SensorRows::default();
    let all: Vec<usize> = (0..images.n).collect();
    for step in all.chunks(step_len) {
        let maps: Vec<Vec<f32>> = step
            .iter()
            .map(|&i| images.depth[i * px..(i + 1) * px].to_vec())
            .collect();
        p.depth_rows(&maps, images.side, &mut depth)?;
    }
    p.depth_rows(&[vec![0f32; px]], images.side, &mut depth)?;
    Ok(depth)
}

/// The clean and blank rows of `clean` (checked against `images`), with
/// exactly the probes `p` asks for (see [`build_on`]).
fn clean_rows_of(
    p: &Producers<'_>,
    images: &Images,
    clean: SensorBank,
    step_len: usize,
) -> Result<(SensorRows, SensorRows)> {
    let n = images.n;
    let px = images.side * images.side;
    if clean.n != n
        || !clean.rgb_slots.is_empty()
        || !clean.depth_slots.is_empty()
        || clean.rgb.len() != n + 1
        || clean.depth.len() != n + 1
    {
        return Err(Error::Compute(format!(
            "clean rows of {} samples with {} slots given for a bank of {n} samples",
            clean.n,
            clean.rgb_slots.len() + clean.depth_slots.len()
        )));
    }
    let (mut rgb, mut depth) = (clean.rgb, clean.depth);
    if !p.probes {
        for rows in [&mut rgb, &mut depth] {
            (rows.probe_dim, rows.probes) = (0, Vec::new());
        }
        return Ok((rgb, depth));
    }
    if rgb.probe_dim == 0 {
        // The appearance statistics need the encoder's activations, not just
        // the stored embeddings: encode the clean rows again, in `build`'s
        // batches, so the embeddings keep their bits.
        rgb = clean_rgb_rows(p, images, step_len, None)?;
    }
    if depth.probe_dim == 0 {
        depth.probes = (0..n)
            .flat_map(|i| depth_probes(&images.depth[i * px..(i + 1) * px]))
            .chain(depth_probes(&vec![0f32; px]))
            .collect();
        depth.probe_dim = DEPTH_PROBES;
    }
    Ok((rgb, depth))
}

impl SensorBank {
    /// The clean and blank rows alone (rows `0 ..= n`): the bank of the
    /// same images and producers with no slots, for [`build_on`].
    pub fn clean_part(&self) -> SensorBank {
        let part = |rows: &SensorRows| SensorRows {
            dim: rows.dim,
            probe_dim: rows.probe_dim,
            values: rows.values[..(self.n + 1) * rows.dim].to_vec(),
            probes: rows.probes[..(self.n + 1) * rows.probe_dim].to_vec(),
        };
        SensorBank {
            n: self.n,
            depth: part(&self.depth),
            rgb: part(&self.rgb),
            rgb_slots: Vec::new(),
            depth_slots: Vec::new(),
            classes: self.classes.clone(),
        }
    }

    /// Per-feature statistics of the clean samples `rows` (the training
    /// split), for the head's input standardisation (as
    /// [`crate::features::FeatureCache::input_stats`]).
    pub fn input_stats(&self, rows: &[usize]) -> InputStats {
        let (depth_mean, depth_std) = column_stats(&self.depth.values, self.depth.dim, rows);
        let (embedding_mean, embedding_std) = column_stats(&self.rgb.values, self.rgb.dim, rows);
        InputStats {
            depth_mean,
            depth_std,
            embedding_mean,
            embedding_std,
        }
    }

    /// Row index of `pick`.
    pub fn index(&self, pick: Pick) -> usize {
        match pick {
            Pick::Sample(i) => i,
            Pick::Blank => self.n,
            Pick::Slot(s, i) => self.n + 1 + s * self.n + i,
        }
    }

    /// Whether the rows carry probes.
    pub fn has_probes(&self) -> bool {
        self.rgb.probe_dim > 0 && self.depth.probe_dim > 0
    }

    /// Head inputs of `(depth pick, RGB pick)` pairs.
    pub fn batch(&self, pairs: &[(Pick, Pick)], dev: &Device) -> Result<HeadInputs> {
        let (dd, de) = (self.depth.dim, self.rgb.dim);
        let mut d = Vec::with_capacity(pairs.len() * dd);
        let mut e = Vec::with_capacity(pairs.len() * de);
        for &(dp, ep) in pairs {
            d.extend_from_slice(self.depth.row(self.index(dp)));
            e.extend_from_slice(self.rgb.row(self.index(ep)));
        }
        let b = pairs.len();
        let probes = if self.has_probes() {
            let rows = pairs.iter().map(|&(dp, ep)| {
                (
                    self.rgb.probe(self.index(ep)),
                    self.depth.probe(self.index(dp)),
                )
            });
            Some(probe_rows(rows, dev)?)
        } else {
            None
        };
        Ok(HeadInputs {
            depth: Tensor::from_vec(d, (b, dd), dev)?,
            embedding: Tensor::from_vec(e, (b, de), dev)?,
            probes,
        })
    }

    /// The probes of every clean sample: `[n, RGB_PROBES]` RGB, `[n, 2]` depth.
    pub fn clean_probes(&self) -> (&[f32], &[f32]) {
        (
            &self.rgb.probes[..self.n * self.rgb.probe_dim],
            &self.depth.probes[..self.n * self.depth.probe_dim],
        )
    }

    /// The slot index of RGB slot `name` / depth slot `name`.
    pub fn rgb_slot(&self, name: &str) -> Option<usize> {
        self.rgb_slots.iter().position(|s| s == name)
    }

    pub fn depth_slot(&self, name: &str) -> Option<usize> {
        self.depth_slots.iter().position(|s| s == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::{DepthNetConfig, SegNetConfig};
    use crate::train::corruption::{DepthOp, RgbOp};
    use candle_core::DType;
    use candle_nn::{VarBuilder, VarMap};

    fn images(n: usize, side: usize) -> Images {
        let mut rng = Rng::new(7);
        Images {
            side,
            n,
            rgb: (0..n * 3 * side * side)
                .map(|_| rng.below(256) as u8)
                .collect(),
            labels: vec![0; n * side * side],
            depth: (0..n * side * side).map(|_| rng.uniform() as f32).collect(),
            steer: vec![0.0; n],
            episode: vec![0; n],
        }
    }

    /// Clean rows taken from a bank with no slots, with or without its
    /// probes, give the bank `build` computes from scratch, bit for bit.
    #[test]
    fn a_bank_built_on_clean_rows_equals_one_built_from_scratch() {
        let (seg_vm, depth_vm) = (VarMap::new(), VarMap::new());
        // The appearance probe needs 16 and 32 channels in the first two convs.
        let seg_cfg = SegNetConfig {
            channels: vec![16, 32, 16, 16],
            embedding_dim: 4,
            n_classes: 3,
            ..Default::default()
        };
        let seg = SegNet::new(
            &seg_cfg,
            VarBuilder::from_varmap(&seg_vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let depth = DepthNet::new(
            &DepthNetConfig::default(),
            VarBuilder::from_varmap(&depth_vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        // 5 samples in batches of 2: a short last batch, as in real banks.
        let ims = images(5, 128);
        let p = Producers {
            seg: &seg,
            depth: &depth,
            probes: true,
            decoder: true,
            classes: false,
            max_depth_m: 50.0,
            batch: 2,
        };
        let bare = Producers { probes: false, ..p };
        let slots = || -> (Vec<Slot<RgbDraw>>, Vec<Slot<DepthDraw>>) {
            let rgb: RgbDraw = Box::new(|_| RgbOp::Noise { sigma: 0.1 });
            let depth: DepthDraw = Box::new(|_| DepthOp::Noise { sigma: 0.05 });
            (
                vec![Slot {
                    name: "noise".into(),
                    seed: 3,
                    draw: rgb,
                }],
                vec![Slot {
                    name: "noise".into(),
                    seed: 4,
                    draw: depth,
                }],
            )
        };
        let (rgb_slots, depth_slots) = slots();
        for producers in [p, bare] {
            let whole = build(&producers, &ims, &rgb_slots, &depth_slots).unwrap();
            assert_eq!(whole.rgb.len(), 5 + 1 + 5);
            // The rows differ (a net with dead units would prove nothing).
            assert_ne!(whole.rgb.row(0), whole.rgb.row(1));
            for clean_with in [p, bare] {
                let clean = build(&clean_with, &ims, &[], &[]).unwrap();
                if clean_with.probes == producers.probes {
                    assert_eq!(clean, whole.clean_part());
                }
                let on = build_on(&producers, &ims, Some(clean), &rgb_slots, &depth_slots).unwrap();
                assert_eq!(
                    on, whole,
                    "probes {} on clean probes {}",
                    producers.probes, clean_with.probes
                );
            }
        }
        // A bank asked for the classes keeps its decoder pass's: those of
        // decoding its clean embeddings again in the same batches; the rows
        // are the same with or without.
        let with_classes = Producers { classes: true, ..p };
        let kept = build(&with_classes, &ims, &rgb_slots, &depth_slots).unwrap();
        let whole = build(&p, &ims, &rgb_slots, &depth_slots).unwrap();
        assert!(whole.classes.is_empty());
        assert_eq!(
            SensorBank {
                classes: Vec::new(),
                ..kept.clone()
            },
            whole
        );
        let px = 128 * 128;
        let mut again = Vec::new();
        for first in (0..5).step_by(2) {
            let b = 2.min(5 - first);
            let e = Tensor::from_slice(
                &whole.rgb.values[first * whole.rgb.dim..(first + b) * whole.rgb.dim],
                (b, whole.rgb.dim),
                &Device::Cpu,
            )
            .unwrap();
            again.extend(decoder_classes(&seg.decode(&e).unwrap()).unwrap());
        }
        assert_eq!(kept.classes.len(), 5 * px);
        assert_eq!(kept.classes, again);
        // Not for a bare bank (no decoder pass), nor clean rows taken from another.
        let bare_classes = Producers {
            probes: false,
            ..with_classes
        };
        assert!(build(&bare_classes, &ims, &[], &[])
            .unwrap()
            .classes
            .is_empty());
        let clean = build(&p, &ims, &[], &[]).unwrap();
        let on = build_on(&with_classes, &ims, Some(clean), &rgb_slots, &depth_slots).unwrap();
        assert!(on.classes.is_empty());

        // Clean rows of other images are refused, not mixed in.
        let other = build(&p, &images(4, 128), &[], &[]).unwrap();
        let err = build_on(&p, &ims, Some(other), &rgb_slots, &depth_slots).unwrap_err();
        assert!(err.to_string().contains("clean rows of 4 samples"), "{err}");
    }

    /// `decoder_classes` is candle's `argmax(1)` as `u8`: ties (the first
    /// class wins), NaN logits, a non-contiguous input, a short plane.
    #[test]
    fn decoder_classes_are_candles_argmax() {
        use candle_core::DType;
        let mut rng = Rng::new(5);
        for (b, c, h, w) in [(3, 8, 16, 16), (2, 5, 3, 7), (1, 1, 4, 4)] {
            // Logits on a coarse grid, so that ties are frequent; some NaN.
            let v: Vec<f32> = (0..b * c * h * w)
                .map(|_| match rng.below(40) {
                    0 => f32::NAN,
                    k => (k % 4) as f32,
                })
                .collect();
            let x = Tensor::from_vec(v, (b, c, h, w), &Device::Cpu).unwrap();
            let t = x.transpose(2, 3).unwrap();
            for x in [x, t] {
                let want = x
                    .argmax(1)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_dtype(DType::U8)
                    .unwrap()
                    .to_vec1::<u8>()
                    .unwrap();
                assert_eq!(decoder_classes(&x).unwrap(), want, "{:?}", x.dims());
            }
        }
    }
}
