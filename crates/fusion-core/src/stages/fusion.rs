//! Stage 3, `fusion-train`: a fusion head (`models::fusion`, mode from TOML)
//! over the frozen seg encoder and depth perception named in the config.
//!
//! The producers are loaded read-only and checked (names, shapes, stage);
//! because they are frozen, their outputs for every sample and for a blank
//! RGB / depth image are computed once ([`crate::features::cache`]) and the head
//! trains on that cache. The paper's failure injection
//! ([`crate::train::failure`]) re-draws each sample's sensor condition every
//! epoch: blank depth, RGB swapped with another training sample's, blank RGB,
//! or both correct.
//!
//! Validation reports the Huber loss with both sensors, depth only (blank
//! RGB), RGB only (blank depth) and swapped RGB; early stopping watches their
//! mixture weighted by the failure probabilities. `fusion.safetensors` records
//! the resolved config and the sha256 of each frozen input in its metadata
//! (`fusion.inputs`), as does `metrics.json`.

use std::cell::RefCell;
use std::collections::hash_map::Entry;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use fusion_sim::Rng;
use serde_json::{json, Map, Value};

use super::depth::MAX_DEPTH_KEY;
use super::preamble::{mean_steer_baseline, open_training_data, TrainingData};
use super::run_dir::{precheck, prepare, RunOptions};
use crate::config::fusion::FusionTrainConfig;
use crate::data::cache::CachePolicy;
use crate::data::images::Split;
use crate::data::Wanted;
use crate::error::{Error, Result};
use crate::eval::report::sig3;
use crate::features::bank::{self, Pick, SensorBank};
use crate::features::frozen::{load_prefixed, FrozenFile};
use crate::features::injection::{training_slots, TrainingSlots};
use crate::features::store;
use crate::models::fusion::FusedInputs;
use crate::models::{build_initialised, fusion, DepthNet, FusionHead, SegNet};
use crate::train::epoch::{BatchLoss, STREAM_INIT};
use crate::train::gradients::GradientMap;
use crate::train::loss::laplace_nll;
use crate::train::{
    huber, split_for_training, AdamW, FailureInjector, RgbFailureKind, Task, Validation,
};

pub const STAGE: &str = "fusion";
pub const OUTPUT_FILE: &str = "fusion.safetensors";
pub use crate::features::frozen::INPUTS_KEY;

/// What a finished (or stopped) run produced.
#[derive(Debug, Clone)]
pub struct FusionOutcome {
    pub weights: Option<PathBuf>,
    /// Validation Huber loss per condition of the best weights:
    /// `both`, `depth_only`, `rgb_only`, `rgb_swapped`.
    pub val: Map<String, Value>,
}

/// The frozen producers, loaded and checked.
pub struct Producers {
    pub seg: SegNet,
    pub depth: DepthNet,
    /// The seg decoder's trained weights are loaded (the probes need them).
    pub decoder: bool,
    pub seg_file: FrozenFile,
    pub depth_file: FrozenFile,
    /// `fusion.inputs`: what the head is built from.
    pub inputs: Value,
}

/// Loads the frozen seg encoder and depth perception named in `cfg`;
/// `config_path` names the config in errors about its fields. Reusable by
/// evaluation.
pub fn load_producers(cfg: &FusionTrainConfig, config_path: &Path) -> Result<Producers> {
    let dev = Device::Cpu;
    let seg_vm = VarMap::new();
    let seg = SegNet::new(
        &cfg.seg.model,
        VarBuilder::from_varmap(&seg_vm, DType::F32, &dev),
    )?;
    let seg_file = load_prefixed(&cfg.seg.weights, &seg_vm, "encoder", &cfg.seg.prefix, "seg")?;
    // The seg entropy (a health probe) needs the decoder. The health head
    // requires it; any other head loads it where the file has one, so that
    // the corrupted-row bank it stores for later heads carries the true
    // entropy: with the decoder's random initial weights it was noise, and
    // a health head that read such a bank trained on it.
    let decoder = if cfg.head.mode == fusion::FusionMode::HealthConditional {
        load_prefixed(&cfg.seg.weights, &seg_vm, "decoder", "decoder", "seg")?;
        true
    } else {
        load_prefixed(&cfg.seg.weights, &seg_vm, "decoder", "decoder", "seg").is_ok()
    };
    let depth_vm = VarMap::new();
    let depth = DepthNet::new(
        &cfg.depth.model,
        VarBuilder::from_varmap(&depth_vm, DType::F32, &dev),
    )?;
    let depth_file = load_prefixed(
        &cfg.depth.weights,
        &depth_vm,
        "perception",
        &cfg.depth.prefix,
        "depth",
    )?;
    // The health gate's depth-net fallback steers with the depth net's own
    // control layers, copied into the head.
    if cfg.head.fallback() == Some(fusion::GateFallback::DepthNet) {
        load_prefixed(&cfg.depth.weights, &depth_vm, "control", "control", "depth")?;
    }
    if let Some(v) = depth_file.metadata.get(MAX_DEPTH_KEY) {
        let trained: f32 = v.parse().map_err(|_| {
            Error::weights(
                &cfg.depth.weights,
                format!("metadata {MAX_DEPTH_KEY} = {v:?} is not a number"),
            )
        })?;
        if trained != cfg.depth.max_depth_m {
            return Err(Error::field(
                config_path,
                None,
                "depth.max_depth_m",
                format!(
                    "{} but {} was trained with max_depth_m = {trained}",
                    cfg.depth.max_depth_m,
                    cfg.depth.weights.display()
                ),
            ));
        }
    }
    let inputs = json!({
        "seg": { "path": cfg.seg.weights, "prefix": cfg.seg.prefix, "sha256": seg_file.sha256 },
        "depth": { "path": cfg.depth.weights, "prefix": cfg.depth.prefix, "sha256": depth_file.sha256 },
    });
    Ok(Producers {
        seg,
        depth,
        decoder,
        seg_file,
        depth_file,
        inputs,
    })
}

/// Sensor conditions of validation, in report order.
pub const VAL_CONDITIONS: [&str; 4] = ["both", "depth_only", "rgb_only", "rgb_swapped"];

/// Validation condition of the generic corruptions (only with corruptions
/// configured): each validation sample under one configured kind in turn.
pub const VAL_CORRUPTED: &str = "corrupted";

/// Validation batches' fused-step inputs and targets, by (condition, batch).
type ValInputs = HashMap<(usize, usize), (FusedInputs, Vec<f32>)>;

struct FusionTask<'a> {
    head: &'a FusionHead,
    /// `head` detached: validation records no autograd graph (same bits).
    val_head: FusionHead,
    /// Train with the head's fused step (`FusionHead::fused_step`) where its
    /// mode has one; `FUSION_HEAD_STEP=candle` keeps candle's autograd (the
    /// reference).
    fused: bool,
    bank: &'a SensorBank,
    slots: &'a TrainingSlots,
    episode: &'a [usize],
    steer: &'a [f32],
    train: &'a [usize],
    val: &'a [usize],
    injector: &'a FailureInjector,
    /// Weights of `VAL_CONDITIONS` (and `VAL_CORRUPTED`) in the early-stopping loss.
    mix: [f64; 5],
    /// The fused step's constant part of each validation batch, by
    /// (condition, batch): the same every epoch (the gate is fitted before
    /// training and the pairs are fixed), so computed once.
    val_inputs: RefCell<ValInputs>,
    baseline: f64,
    batch: usize,
    dev: Device,
}

/// A batch's losses: the Huber loss of the steer, the Laplace NLL of the
/// certainty net (when the head has one), the multipliers.
struct Losses {
    huber: Tensor,
    nll: Option<Tensor>,
    multipliers: Option<Tensor>,
}

impl FusionTask<'_> {
    fn loss(&self, head: &FusionHead, pairs: &[(Pick, Pick)], targets: &[usize]) -> Result<Losses> {
        let x = self.bank.batch(pairs, &self.dev)?; // [B, 5], [B, 64], [B, 3]
        let y: Vec<f32> = targets.iter().map(|&i| self.steer[i]).collect();
        let y = Tensor::from_vec(y, (targets.len(), 1), &self.dev)?; // [B, 1]
        let out = head.forward_with_probes(&x.depth, &x.embedding, x.probes.as_ref())?;
        let nll = match &out.log_scale {
            Some(s) => Some(laplace_nll(&out.steer.detach(), s, &y)?),
            None => None,
        };
        Ok(Losses {
            huber: huber(&out.steer, &y)?,
            nll,
            multipliers: out.multipliers,
        })
    }
}

impl FusionTask<'_> {
    /// A validation batch's Huber loss, NLL and multipliers: the fused
    /// forward where the head has one, else candle's graph-free forward.
    /// `batch` is the batch's (condition, index) in validation's fixed order.
    fn val_losses(
        &self,
        batch: (usize, usize),
        pairs: &[(Pick, Pick)],
        targets: &[usize],
    ) -> Result<(f32, Option<f32>, Option<Tensor>)> {
        if self.fused && self.head.has_fused_step() {
            let mut cache = self.val_inputs.borrow_mut();
            let (inputs, y) = match cache.entry(batch) {
                Entry::Occupied(o) => o.into_mut(),
                Entry::Vacant(v) => {
                    let x = self.bank.batch(pairs, &self.dev)?;
                    let y: Vec<f32> = targets.iter().map(|&i| self.steer[i]).collect();
                    let Some(inputs) =
                        self.head
                            .fused_inputs(&x.depth, &x.embedding, x.probes.as_ref())?
                    else {
                        return Err(Error::Compute(
                            "fusion head: a fused step without fused inputs".into(),
                        ));
                    };
                    v.insert((inputs, y))
                }
            };
            let step = self.head.fused_step_on(inputs, y, false)?;
            return Ok((step.huber, step.nll, None));
        }
        let losses = self.loss(&self.val_head, pairs, targets)?;
        let nll = match losses.nll {
            Some(nll) => Some(nll.to_scalar::<f32>()?),
            None => None,
        };
        Ok((losses.huber.to_scalar::<f32>()?, nll, losses.multipliers))
    }
}

impl FusionTask<'_> {
    /// `VAL_CONDITIONS`, plus `VAL_CORRUPTED` with corruptions configured.
    fn val_condition_names(&self) -> Vec<&'static str> {
        let mut names: Vec<&str> = VAL_CONDITIONS.to_vec();
        if !self.slots.kinds().is_empty() {
            names.push(VAL_CORRUPTED);
        }
        names
    }

    /// The bank rows of validation positions `chunk` under condition `c`
    /// (an index of [`Self::val_condition_names`]).
    fn val_pairs(&self, c: usize, chunk: &[usize]) -> Vec<(Pick, Pick)> {
        let nv = self.val.len();
        let kinds = self.slots.kinds();
        chunk
            .iter()
            .map(|&k| {
                let i = self.val[k];
                match c {
                    0 => (Pick::Sample(i), Pick::Sample(i)),
                    1 => (Pick::Sample(i), Pick::Blank),
                    2 => (Pick::Blank, Pick::Sample(i)),
                    // A fixed other validation sample: deterministic.
                    3 => (Pick::Sample(i), Pick::Sample(self.val[(k + nv / 2) % nv])),
                    // Kind k mod kinds, first variant, a mid-range lag.
                    _ => self
                        .slots
                        .picks(kinds[k % kinds.len()], 0, 15, i, self.episode),
                }
            })
            .collect()
    }

    /// The validation mixture of Huber losses of the head through its
    /// forward (`forward_with_probes`, as evaluate runs it: the path blend
    /// included), and each condition's loss.
    fn forward_val_mixture(&self) -> Result<(f64, Vec<f64>)> {
        let nv = self.val.len();
        let positions: Vec<usize> = (0..nv).collect();
        let mut per_condition = Vec::new();
        let mut mixed = 0f64;
        for c in 0..self.val_condition_names().len() {
            let mut sum = 0f64;
            for chunk in positions.chunks(VAL_FORWARD_ROWS) {
                let pairs = self.val_pairs(c, chunk);
                let targets: Vec<usize> = chunk.iter().map(|&k| self.val[k]).collect();
                let l = self.loss(&self.val_head, &pairs, &targets)?;
                sum += f64::from(l.huber.to_scalar::<f32>()?) * chunk.len() as f64;
            }
            let loss = sum / nv.max(1) as f64;
            mixed += self.mix[c] * loss;
            per_condition.push(loss);
        }
        Ok((mixed, per_condition))
    }

    /// Fits the path blend's fused weight on the validation episodes: of
    /// the grid `1, 1 - 1/BLEND_STEPS, ..., 0` the weight with the lowest
    /// validation mixture (the training mixture of failures, so a blend that
    /// helps clean frames but hurts swapped ones pays for both); ties keep
    /// the larger weight. Returns the weight and a log line.
    fn fit_path_blend(&self, varmap: &VarMap) -> Result<(f32, String)> {
        let mut scored = Vec::with_capacity(BLEND_STEPS + 1);
        for k in (0..=BLEND_STEPS).rev() {
            let w = k as f32 / BLEND_STEPS as f32;
            self.head.set_fused_weight(varmap, w)?;
            scored.push((w, self.forward_val_mixture()?));
        }
        let mut best = &scored[0];
        for s in &scored[1..] {
            if s.1 .0 < best.1 .0 {
                best = s;
            }
        }
        let (w, (loss, per_condition)) = best;
        self.head.set_fused_weight(varmap, *w)?;
        let at = |s: &(f32, (f64, Vec<f64>))| {
            let both = s.1 .1[0];
            format!("mixture {}, both {}", sig3(s.1 .0 * 1e3), sig3(both * 1e3))
        };
        let names = self.val_condition_names();
        let parts: Vec<String> = names
            .iter()
            .zip(per_condition)
            .map(|(n, l)| format!("{n} {}", sig3(l * 1e3)))
            .collect();
        Ok((
            *w,
            format!(
                "path blend on the validation rows: fused weight {w:.2} (huber e-3: fused path alone {}; RGB path alone {}; blend {}: {})",
                at(&scored[0]),
                at(&scored[BLEND_STEPS]),
                sig3(loss * 1e3),
                parts.join(" ")
            ),
        ))
    }
}

/// Steps of the path blend's grid of fused weights (docs/models.md, "The
/// path blend"): 0.05 apart.
const BLEND_STEPS: usize = 20;

/// Rows per forward of [`FusionTask::forward_val_mixture`].
const VAL_FORWARD_ROWS: usize = 1024;

impl Task for FusionTask<'_> {
    fn batch_loss(&mut self, batch: &[usize], rng: &mut Rng) -> Result<BatchLoss> {
        let n = self.train.len();
        let mut pairs = Vec::with_capacity(batch.len());
        let mut targets = Vec::with_capacity(batch.len());
        for &p in batch {
            let i = self.train[p];
            let cond = self.injector.draw(rng, p, n)?;
            let train = self.train;
            pairs.push(
                self.slots
                    .condition_picks(cond, i, |j| train[j], self.episode, rng),
            );
            targets.push(i);
        }
        if self.fused {
            let x = self.bank.batch(&pairs, &self.dev)?;
            let y: Vec<f32> = targets.iter().map(|&i| self.steer[i]).collect();
            let step = self
                .head
                .fused_step(&x.depth, &x.embedding, x.probes.as_ref(), &y, true)?;
            if let Some(step) = step {
                let mut grads = GradientMap::new();
                for (var, g) in step.grads {
                    grads.insert(&var, g);
                }
                return Ok(BatchLoss::Computed {
                    loss: step.loss,
                    grads,
                });
            }
        }
        let l = self.loss(self.head, &pairs, &targets)?;
        Ok(match l.nll {
            Some(nll) => (l.huber + nll)?,
            None => l.huber,
        }
        .into())
    }

    fn validate(&mut self) -> Result<Validation> {
        let nv = self.val.len();
        let mut metrics = Map::new();
        let mut mixed = 0f64;
        let mut log = Vec::new();
        let names = self.val_condition_names();
        let mut nll_sum = 0f64;
        for (c, name) in names.iter().enumerate() {
            let (mut sum, mut msum, mut mcount) = (0f64, [0f64; 2], 0usize);
            let positions: Vec<usize> = (0..nv).collect();
            for (k, chunk) in positions.chunks(self.batch).enumerate() {
                let pairs = self.val_pairs(c, chunk);
                let targets: Vec<usize> = chunk.iter().map(|&k| self.val[k]).collect();
                let (l, nll, m) = self.val_losses((c, k), &pairs, &targets)?;
                if let Some(nll) = nll {
                    nll_sum += self.mix[c] * f64::from(nll) * chunk.len() as f64;
                }
                sum += f64::from(l) * chunk.len() as f64;
                if let Some(m) = m {
                    let s = m.sum(0)?.to_vec1::<f32>()?; // [B, 2] -> [2]
                    msum[0] += f64::from(s[0]);
                    msum[1] += f64::from(s[1]);
                    mcount += chunk.len();
                }
            }
            let loss = sum / nv.max(1) as f64;
            mixed += self.mix[c] * loss;
            metrics.insert(format!("huber_{name}"), json!(loss));
            if mcount > 0 {
                metrics.insert(
                    format!("multipliers_{name}"),
                    json!([msum[0] / mcount as f64, msum[1] / mcount as f64]),
                );
            }
            log.push(format!("{name} {}", sig3(loss * 1e3)));
        }
        metrics.insert("huber_mixture".into(), json!(mixed));
        if self.head.has_certainty() {
            metrics.insert(
                "laplace_nll_mixture".into(),
                json!(nll_sum / nv.max(1) as f64),
            );
        }
        metrics.insert("baseline_mean_steer_huber".into(), json!(self.baseline));
        Ok(Validation {
            loss: mixed,
            metrics,
            log: format!("huber e-3: {}", log.join(" ")),
        })
    }
}

/// `FUSION_HEAD_STEP`: `fused` (default) or `candle`.
fn fused_step_from_env() -> Result<bool> {
    match std::env::var(HEAD_STEP_ENV).ok().as_deref() {
        None | Some("") | Some("fused") => Ok(true),
        Some("candle") => Ok(false),
        Some(other) => Err(Error::invalid(
            format!("${HEAD_STEP_ENV}"),
            format!("{other:?}: expected fused or candle (environment variable)"),
        )),
    }
}

/// Environment variable choosing the heads' training step.
pub const HEAD_STEP_ENV: &str = "FUSION_HEAD_STEP";

/// Weights of (both, depth only, RGB only, swapped, corrupted) in the
/// validation loss: the training mixture of the failure config.
fn mixture(injector: &FailureInjector) -> [f64; 5] {
    let f = injector.config();
    let kinds = &f.rgb_failure_kinds;
    let swap_share = match (
        kinds.contains(&RgbFailureKind::Swap),
        kinds.contains(&RgbFailureKind::Blank),
    ) {
        (true, true) => f.p_swap,
        (true, false) => 1.0,
        _ => 0.0,
    };
    let corrupt: f64 = f.corruptions.values().sum();
    let both = 1.0 - f.p_depth_blank - f.p_rgb_fail - corrupt;
    [
        both,
        f.p_rgb_fail * (1.0 - swap_share),
        f.p_depth_blank,
        f.p_rgb_fail * swap_share,
        corrupt,
    ]
}

/// Gate scores `[rows, 2]` (depth, RGB) of the bank's `pairs`, row-major.
fn gate_scores(head: &FusionHead, bank: &SensorBank, pairs: &[(Pick, Pick)]) -> Result<Vec<f32>> {
    let mut out = Vec::with_capacity(2 * pairs.len());
    for chunk in pairs.chunks(1024) {
        let x = bank.batch(chunk, &Device::Cpu)?;
        let q = x
            .probes
            .as_ref()
            .ok_or_else(|| Error::Compute("the health gate needs the bank's probes".into()))?;
        let s = head.gate_scores(&x.depth, &x.embedding, q)?; // [B, 2]
        out.extend(s.flatten_all()?.to_vec1::<f32>()?);
    }
    Ok(out)
}

/// The fraction of the rows of gate scores `scores` (`[rows, 2]`,
/// row-major) whose column `col` exceeds `threshold`.
fn share_above(scores: &[f32], col: usize, threshold: f32) -> f64 {
    let fired = scores
        .iter()
        .skip(col)
        .step_by(2)
        .filter(|&&v| v > threshold)
        .count();
    fired as f64 / (scores.len() / 2).max(1) as f64
}

/// Fits the health gate of a health head on the clean rows of the
/// validation episodes at false-alarm budget `fa` (docs/models.md, "The
/// health gate") and sets it in `varmap`; returns a log line with the
/// thresholds, the clean rows gated on each split and how often each
/// corruption slot trips the gate.
fn fit_gate(
    head: &FusionHead,
    varmap: &VarMap,
    bank: &SensorBank,
    split: &Split,
    fa: f64,
    prior_steer: f64,
) -> Result<String> {
    let train = &split.train;
    // Calibrated on episodes the health statistics were not fitted on (the
    // validation split, never empty: other towns, other drives), so the
    // budget is a false-alarm rate on new drives rather than on the rows
    // the Gaussians were fitted to.
    let calibration = &split.val;
    if calibration.is_empty() {
        return Err(Error::Compute(
            "the health gate sets its thresholds on the clean validation rows, and the validation episodes hold no frame".into(),
        ));
    }
    let clean_scores = |rows: &[usize]| {
        let pairs: Vec<(Pick, Pick)> = rows
            .iter()
            .map(|&i| (Pick::Sample(i), Pick::Sample(i)))
            .collect();
        gate_scores(head, bank, &pairs)
    };
    let s = clean_scores(calibration)?;
    let column = |c: usize| -> Vec<f32> { s.iter().skip(c).step_by(2).copied().collect() };
    let n = bank.n;
    // The blank inputs' own scores (each sensor's score reads its own inputs only).
    let blank = gate_scores(head, bank, &[(Pick::Blank, Pick::Blank)])?;
    let fit = crate::models::health::GateFit {
        depth_threshold: crate::models::health::gate_threshold(&column(0), fa),
        rgb_threshold: crate::models::health::gate_threshold(&column(1), fa),
        depth_median: crate::models::health::median(&column(0)),
        rgb_median: crate::models::health::median(&column(1)),
        depth_blank_score: blank[0],
        rgb_blank_score: blank[1],
        prior_steer: prior_steer as f32,
        blank_depth: bank.depth.row(n).to_vec(),
        blank_depth_probes: bank.depth.probe(n).to_vec(),
        blank_embedding: bank.rgb.row(n).to_vec(),
        blank_rgb_probes: bank.rgb.probe(n).to_vec(),
    };
    head.set_gate(varmap, &fit)?;
    // How often the gate fires on the training rows of each slot.
    let mut rates = Vec::new();
    let slots = bank
        .rgb_slots
        .iter()
        .enumerate()
        .map(|(k, name)| (name, 1, k, true))
        .chain(
            bank.depth_slots
                .iter()
                .enumerate()
                .map(|(k, name)| (name, 0, k, false)),
        );
    for (name, col, k, rgb) in slots {
        let pairs: Vec<(Pick, Pick)> = train
            .iter()
            .map(|&i| {
                if rgb {
                    (Pick::Sample(i), Pick::Slot(k, i))
                } else {
                    (Pick::Slot(k, i), Pick::Sample(i))
                }
            })
            .collect();
        let sc = gate_scores(head, bank, &pairs)?;
        let thr = if rgb {
            fit.rgb_threshold
        } else {
            fit.depth_threshold
        };
        rates.push(format!("{name} {:.2}", share_above(&sc, col, thr)));
    }
    // The clean false-alarm rates (depth, RGB) on both splits, each scored
    // from its own rows (so the log checks the fit rather than restating it).
    let mut clean = Vec::new();
    for (name, rows) in [("training", train), ("validation", &split.val)] {
        let sc = &clean_scores(rows)?;
        clean.push(format!(
            "{name} {:.4}, {:.4}",
            share_above(sc, 0, fit.depth_threshold),
            share_above(sc, 1, fit.rgb_threshold)
        ));
    }
    Ok(format!(
        "health gate at false-alarm budget {fa} on the validation rows: thresholds depth {:.3}, RGB {:.3} (clean medians {:.3}, {:.3}; blank inputs {:.3}, {:.3}; prior steer {:.4}); clean rows gated (depth, RGB): {}; fires on training rows: {}",
        fit.depth_threshold,
        fit.rgb_threshold,
        fit.depth_median,
        fit.rgb_median,
        fit.depth_blank_score,
        fit.rgb_blank_score,
        fit.prior_steer,
        clean.join("; "),
        rates.join(", ")
    ))
}

/// Whether the run folder already holds a head trained from the same config
/// *and* from the same frozen producer files (their sha256 is compared with
/// the one recorded in the output).
pub fn up_to_date(config_path: &Path, opts: &RunOptions) -> Result<bool> {
    let cfg = load_config(config_path, opts)?;
    if !super::run_dir::is_current(&cfg.run_dir, OUTPUT_FILE, &cfg)? {
        return Ok(false);
    }
    let out = cfg.run_dir.join(OUTPUT_FILE);
    let bytes = std::fs::read(&out).map_err(|e| Error::io(&out, e))?;
    let recorded: Value = safetensors::SafeTensors::read_metadata(&bytes)
        .ok()
        .and_then(|(_, m)| {
            m.metadata()
                .as_ref()
                .and_then(|md| md.get(INPUTS_KEY).cloned())
        })
        .and_then(|text| serde_json::from_str(&text).ok())
        .unwrap_or(Value::Null);
    for (role, path) in [("seg", &cfg.seg.weights), ("depth", &cfg.depth.weights)] {
        let now = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        if recorded[role]["sha256"].as_str()
            != Some(crate::features::frozen::sha256_hex(&now).as_str())
        {
            // The producer was retrained: this head is stale, and retraining it
            // needs the folder cleared.
            return Err(Error::invalid(
                &cfg.run_dir,
                format!("was trained on another {}; remove it or rerun with scripts/pipeline.sh --force", path.display()),
            ));
        }
    }
    Ok(true)
}

/// Runs `fusion-train` with the config at `config_path`.
/// The config at `config_path` with the `--seed` override applied.
pub fn load_config(config_path: &Path, opts: &RunOptions) -> Result<FusionTrainConfig> {
    let mut cfg = FusionTrainConfig::load(config_path)?;
    if let Some(seed) = opts.seed {
        cfg.training.split_seed = Some(cfg.training.split_seed());
        cfg.training.seed = seed;
        cfg.run_dir = cfg.run_dir.join(format!("seed-{seed}"));
    }
    Ok(cfg)
}

/// The training dataset of `cfg`, decoded (or read from its decoded cache).
fn open_data(
    cfg: &FusionTrainConfig,
    reporter: &crate::reporter::Reporter,
) -> Result<TrainingData> {
    open_training_data(
        STAGE,
        &cfg.train_data,
        &[cfg.seg.model.image_size, cfg.depth.model.image_size],
        Wanted {
            rgb: true,
            labels: None,
            depth_max_m: Some(cfg.depth.max_depth_m),
        },
        reporter,
    )
}

/// A head's training rows: its corruption slots and the bank of the frozen
/// producers' outputs, with where the bank came from and the seconds it took.
struct Features {
    slots: TrainingSlots,
    bank: SensorBank,
    source: store::BankSource,
    seconds: f64,
}

/// The bank of `cfg` on `images` (stored, or built and stored: [`store`]);
/// the store's notes go to `reporter`.
fn features(
    cfg: &FusionTrainConfig,
    producers: &Producers,
    ds: &crate::data::Dataset,
    images: &crate::data::Images,
    reporter: &crate::reporter::Reporter,
) -> Result<Features> {
    let t = Instant::now();
    let slots = training_slots(&cfg.failure, images.side);
    let mut notes = Vec::new();
    let (bank, source) = store::build_stored(
        &bank_producers(cfg, producers),
        &bank_inputs(producers),
        ds,
        images,
        &slots.rgb,
        &slots.depth,
        &CachePolicy::from_env()?,
        &mut notes,
    )?;
    for note in notes {
        reporter.line(format!("{STAGE:<6} note: {note}"));
    }
    Ok(Features {
        slots,
        bank,
        source,
        seconds: t.elapsed().as_secs_f64(),
    })
}

/// What the bank of `cfg` is computed with.
fn bank_producers<'a>(cfg: &FusionTrainConfig, producers: &'a Producers) -> bank::Producers<'a> {
    bank::Producers {
        seg: &producers.seg,
        depth: &producers.depth,
        probes: cfg.head.mode == fusion::FusionMode::HealthConditional,
        decoder: producers.decoder,
        classes: false,
        max_depth_m: cfg.depth.max_depth_m,
        batch: cfg.extract_batch,
    }
}

fn bank_inputs(producers: &Producers) -> store::BankInputs<'_> {
    store::BankInputs {
        seg_sha256: &producers.seg_file.sha256,
        depth_sha256: &producers.depth_file.sha256,
    }
}

/// The training dataset of `cfg` without its pixels, and its bank, when the
/// bank is stored (`fusion-train --prepare`, or an earlier head): a head
/// needs only the steer, the episodes and the bank's rows, so it skips
/// reading the decoded cache (1 GB on the paper data). `None` otherwise.
fn stored_features(
    cfg: &FusionTrainConfig,
    producers: &Producers,
) -> Result<Option<(crate::data::Dataset, crate::data::Images, Features)>> {
    let t = Instant::now();
    let dataset = crate::data::Dataset::open(&cfg.train_data)?;
    for size in [cfg.seg.model.image_size, cfg.depth.model.image_size] {
        crate::data::images::check_image_size(&dataset, size)?;
    }
    let images = crate::data::Images::without_pixels(&dataset)?;
    let slots = training_slots(&cfg.failure, images.side);
    let found = store::read_stored(
        &bank_producers(cfg, producers),
        &bank_inputs(producers),
        &dataset,
        images.side,
        &slots.rgb,
        &slots.depth,
        &CachePolicy::from_env()?,
    )?;
    Ok(found.map(|(bank, source)| {
        let seconds = t.elapsed().as_secs_f64();
        let f = Features {
            slots,
            bank,
            source,
            seconds,
        };
        (dataset, images, f)
    }))
}

/// `fusion-train --prepare`: the decoded cache and the stored bank of each
/// config in `configs`, built with every thread of the pool, nothing
/// trained. The pipeline runs it once before the heads fan out, so that no
/// head builds a bank on its one thread while the others wait on its lock.
/// Bank rows do not depend on the thread count (docs/performance.md,
/// "Determinism"), so the heads train the same weights either way.
pub fn prepare_features(configs: &[PathBuf], reporter: &crate::reporter::Reporter) -> Result<()> {
    // The decoded images of the previous config, reused while the next one
    // reads the same dataset the same way (path, image sides, depth clip).
    type DataKey = (PathBuf, [usize; 2], f32);
    let mut open: Option<(DataKey, TrainingData)> = None;
    for path in configs {
        let cfg = load_config(path, &RunOptions::default())?;
        FailureInjector::new(cfg.failure.clone())
            .map_err(|e| Error::field(path, None, "failure", e.to_string()))?;
        let producers = load_producers(&cfg, path)?;
        let key = (
            cfg.train_data.clone(),
            [cfg.seg.model.image_size, cfg.depth.model.image_size],
            cfg.depth.max_depth_m,
        );
        let data = match open.take() {
            Some((k, data)) if k == key => data,
            _ => open_data(&cfg, reporter)?,
        };
        let f = features(&cfg, &producers, &data.dataset, &data.images, reporter)?;
        let rows = f.bank.rgb.len() + f.bank.depth.len() - 2 * (data.images.n + 1);
        reporter.line(format!(
            "{STAGE:<6} {}: {} samples {}, features in {:.1} s ({rows} corrupted rows; {})",
            path.display(),
            data.images.n,
            data.load.describe(),
            f.seconds,
            f.source.describe(),
        ));
        open = Some((key, data));
    }
    Ok(())
}

pub fn run(config_path: &Path, opts: &RunOptions) -> Result<FusionOutcome> {
    let cfg = load_config(config_path, opts)?;
    precheck(&cfg.run_dir, opts)?;
    let injector = FailureInjector::new(cfg.failure.clone())
        .map_err(|e| Error::field(config_path, None, "failure", e.to_string()))?;
    let producers = load_producers(&cfg, config_path)?;
    let (ds, images, load, features) = match stored_features(&cfg, &producers)? {
        Some((ds, images, f)) => (
            ds,
            images,
            "(pixels not read: the bank is stored)".into(),
            f,
        ),
        None => {
            let data = open_data(&cfg, &opts.reporter)?;
            let f = features(
                &cfg,
                &producers,
                &data.dataset,
                &data.images,
                &opts.reporter,
            )?;
            (data.dataset, data.images, data.load.describe(), f)
        }
    };
    let Features {
        slots,
        bank,
        source: bank_source,
        seconds: extract_s,
    } = features;
    let dev = Device::Cpu;
    let seed = cfg.training.seed;
    let health = cfg.head.mode == fusion::FusionMode::HealthConditional;
    let split = split_for_training(&ds, &images, &cfg.training)?;
    if split.train.len() < 2 {
        return Err(Error::invalid(
            ds.root(),
            "fewer than 2 training samples: RGB swaps need another sample",
        ));
    }
    let rows = bank.rgb.len() + bank.depth.len() - 2 * (images.n + 1);
    opts.reporter.line(format!(
        "{STAGE:<6} {}: {} samples {}, features in {extract_s:.1} s ({rows} corrupted rows{}; {}); {} train, {} validation",
        ds.root().display(),
        images.n,
        load,
        if health { ", with probes" } else { "" },
        bank_source.describe(),
        split.train.len(),
        split.val.len(),
    ));
    let (mean_steer, baseline) = mean_steer_baseline(&images, &split);
    let (varmap, head) = build_initialised(&mut Rng::derive(seed, STREAM_INIT), |vb| {
        FusionHead::new(&cfg.head, vb)
    })?;
    if cfg.head.standardise {
        head.set_input_stats(&varmap, &bank.input_stats(&split.train))?;
    }
    if health {
        // Fitted on the clean ClearNoon training split only.
        let (rgb_probes, depth_probes) = bank.clean_probes();
        let fit = crate::models::health::fit(
            &bank.rgb.values,
            bank.rgb.dim,
            &bank.depth.values,
            bank.depth.dim,
            rgb_probes,
            depth_probes,
            &split.train,
        )?;
        head.set_health_fit(&varmap, &fit)?;
        if let Some(fa) = cfg.head.gate_false_alarm {
            let line = fit_gate(&head, &varmap, &bank, &split, fa, mean_steer)?;
            if head.has_depth_net_fallback() {
                head.set_gate_fallback(&varmap, &producers.depth.control_tensors())?;
            }
            opts.reporter.line(format!("{STAGE:<6} {line}"));
        }
    }
    // Only the head's trained variables: the producers are frozen, the input
    // statistics are constants.
    let mut opt = AdamW::from_varmap_where(&varmap, cfg.optimiser.clone(), fusion::is_trained)?;
    let mut run = prepare(&cfg.run_dir, STAGE, &cfg, config_path, opts)?;
    run.metadata
        .insert(INPUTS_KEY.to_string(), producers.inputs.to_string());
    let mix = mixture(&injector);
    let mut task = FusionTask {
        head: &head,
        val_head: head.detached(),
        fused: fused_step_from_env()?,
        bank: &bank,
        slots: &slots,
        episode: &images.episode,
        steer: &images.steer,
        train: &split.train,
        val: &split.val,
        injector: &injector,
        mix,
        val_inputs: RefCell::new(HashMap::new()),
        baseline,
        batch: cfg.training.batch_size,
        dev,
    };
    let trained = run.train(&mut task, &cfg.training, (&varmap, &mut opt), &split)?;
    let Some((outcome, val)) = trained else {
        return Ok(FusionOutcome {
            weights: None,
            val: Map::new(),
        });
    };
    let mut blend = None;
    let out = run.write_output_fitted(&outcome.best_path, &varmap, OUTPUT_FILE, &[], || {
        if head.has_path_blend() {
            blend = Some(task.fit_path_blend(&varmap)?);
        }
        Ok(())
    })?;
    let mut extra = vec![
        ("mode", json!(cfg.head.mode)),
        ("inputs", producers.inputs.clone()),
        ("feature_extraction_s", json!(extract_s)),
    ];
    if let Some((w, line)) = &blend {
        opts.reporter.line(format!("{STAGE:<6} {line}"));
        extra.push(("path_blend_fused_weight", json!(w)));
    }
    run.write_summary(&out, &split, (&outcome, &val), &extra)?;
    opts.reporter.line(format!(
        "{STAGE:<6} best epoch {}: val {} (mean-steer baseline {:.2}e-3)",
        outcome.history.best_epoch,
        val.log,
        baseline * 1e3
    ));
    opts.reporter
        .line(format!("{STAGE:<6} wrote {}", out.display()));
    Ok(FusionOutcome {
        weights: Some(out),
        val: val.metrics,
    })
}
