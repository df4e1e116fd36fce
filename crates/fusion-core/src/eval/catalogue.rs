//! The failure catalogue (issue 13): every head against every failure, the
//! failed-sensor detection score of every status signal, and the certainty
//! heads' calibration.
//!
//! Failures are applied to the training weather's test set (ClearNoon) at a
//! fixed severity ([`catalogue_slots`]); the other weathers' test sets are RGB
//! failures of their own (the same drives, depth unchanged). Each row names
//! its training counterpart: `paper` (blank / swapped, in every
//! failure-trained head's training), `corruption` (a generic corruption of
//! the same family is drawn in training, at random severity: only heads
//! trained with `[failure.corruptions]` saw it) or `none`.
//!
//! Detection: a signal's score on a sample is its distance from the signal's
//! median over the clean test samples of the training weather (Euclidean for
//! the vector C), so that a signal that falls when a sensor fails counts as
//! much as one that rises. AUROC: clean samples (negatives) against the same
//! samples under the failure (positives; for a weather, that weather's
//! samples), [`crate::eval::metrics::auroc`].
//!
//! Beside each head's own status signals, the cross-sensor `disagreement`
//! ([`disagreement`]): how far the steer the RGB input implies (the head
//! with depth blanked) lies from the one the depth input implies (the depth
//! net), scored as it stands: the one signal that could see a valid image or
//! depth map from elsewhere (swapped RGB, a frozen depth frame).

use candle_core::Device;

use super::metrics::{auroc, huber, laplace_coverage, std_dev};
use super::report::{
    CalibrationCell, Catalogue, CatalogueCell, CatalogueRow, DetectionRow, GateRate, GateShare,
    Sensor,
};
use crate::error::Result;
use crate::features::bank::{DepthDraw, Pick, RgbDraw, SensorBank, Slot};
use crate::models::health::SIGNALS;
use crate::models::{DepthNet, FusionHead};
use crate::train::corruption::{DepthOp, RgbOp};

/// Where a failed input comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    Clean,
    Blank,
    Swap,
    Frozen,
    Slot(usize),
    Weather(usize),
}

#[derive(Debug, Clone)]
struct Case {
    name: String,
    sensor: Sensor,
    training: &'static str,
    source: Source,
}

/// A catalogue slot with its training counterpart (`corruption`, `none`).
pub type Labelled<D> = (Slot<D>, &'static str);

/// The fixed-severity failures applied to the training weather's test set:
/// (RGB slots, depth slots), each slot named with its training counterpart.
pub fn catalogue_slots() -> (Vec<Labelled<RgbDraw>>, Vec<Labelled<DepthDraw>>) {
    let rgb = |name: &str, training, op: RgbOp| {
        let draw: RgbDraw = Box::new(move |_| op.clone());
        (
            Slot {
                name: name.into(),
                seed: 0xCA7A_1061,
                draw,
            },
            training,
        )
    };
    let depth = |name: &str, training, op: DepthOp| {
        let draw: DepthDraw = Box::new(move |_| op.clone());
        (
            Slot {
                name: name.into(),
                seed: 0xCA7A_1062,
                draw,
            },
            training,
        )
    };
    let holes: DepthDraw = Box::new(|r: &mut fusion_sim::Rng| {
        // Four holes of a quarter of the side, placed per sample.
        DepthOp::Holes((0..4).map(|_| (r.below(97), r.below(97), 32, 32)).collect())
    });
    (
        vec![
            rgb(
                "fog",
                "corruption",
                RgbOp::Fog {
                    visibility_m: 12.0,
                    airlight: 0.75,
                },
            ),
            rgb(
                "night",
                "none",
                RgbOp::Chain(vec![
                    RgbOp::Gain {
                        gain: [0.06, 0.07, 0.11],
                        offset: 0.0,
                    },
                    RgbOp::Noise { sigma: 0.02 },
                ]),
            ),
            rgb("noise", "corruption", RgbOp::Noise { sigma: 0.15 }),
            rgb("blur", "corruption", RgbOp::Blur { radius: 3 }),
            rgb(
                "over-exposure",
                "none",
                RgbOp::Gain {
                    gain: [2.5; 3],
                    offset: 0.15,
                },
            ),
            rgb(
                "lens-occlusion",
                "none",
                RgbOp::Blot {
                    cx: 0.4,
                    cy: 0.55,
                    radius: 0.3,
                    colour: [0.22, 0.18, 0.13],
                },
            ),
        ],
        vec![
            depth("noise", "corruption", DepthOp::Noise { sigma: 0.05 }),
            (
                Slot {
                    name: "holes".into(),
                    seed: 0xCA7A_1063,
                    draw: holes,
                },
                "corruption",
            ),
            depth("saturated", "none", DepthOp::Fill(1.0)),
        ],
    )
}

/// A test set as the catalogue sees it.
pub struct SetView<'a> {
    pub weather: String,
    pub bank: &'a SensorBank,
    pub targets: Vec<f64>,
    pub episode: &'a [usize],
    /// Training counterpart of each of the bank's RGB / depth slots.
    pub rgb_training: Vec<&'static str>,
    pub depth_training: Vec<&'static str>,
}

/// A loaded head.
pub struct HeadView<'a> {
    /// Index of its model entry.
    pub entry: usize,
    pub seed: u64,
    pub head: &'a FusionHead,
}

/// Everything one head returns for one list of picks.
#[derive(Debug, Clone, Default)]
pub struct HeadOut {
    pub steer: Vec<f64>,
    /// `[M_D, M_E]` (or the gates) per sample.
    pub multipliers: Option<Vec<Vec<f64>>>,
    pub conditional: Option<Vec<Vec<f64>>>,
    pub health: Option<Vec<Vec<f64>>>,
    /// Laplace scale `b` per sample.
    pub scale: Option<Vec<f64>>,
    /// Health gate margins `[depth, RGB]` per sample (> 0: gated).
    pub gate: Option<Vec<Vec<f64>>>,
    /// Per sample 1 where the gated head trusted no sensor and steered the
    /// prior, else 0.
    pub prior: Option<Vec<f64>>,
    /// Cross-sensor disagreement per sample ([`disagreement`]); set by the
    /// catalogue for the first seed of each model entry.
    pub disagreement: Option<Vec<f64>>,
}

fn rows_of(t: &candle_core::Tensor) -> Result<Vec<Vec<f64>>> {
    Ok(t.to_vec2::<f32>()?
        .into_iter()
        .map(|r| r.into_iter().map(f64::from).collect())
        .collect())
}

/// Runs `head` on the rows `picks` of `bank`.
pub fn predict(head: &FusionHead, bank: &SensorBank, picks: &[(Pick, Pick)]) -> Result<HeadOut> {
    let x = bank.batch(picks, &Device::Cpu)?;
    let out = head.forward_with_probes(&x.depth, &x.embedding, x.probes.as_ref())?;
    let col = |t: &candle_core::Tensor| -> Result<Vec<f64>> {
        Ok(t.flatten_all()?
            .to_vec1::<f32>()?
            .into_iter()
            .map(f64::from)
            .collect())
    };
    Ok(HeadOut {
        steer: col(&out.steer)?,
        multipliers: out.multipliers.as_ref().map(rows_of).transpose()?,
        conditional: out.conditional.as_ref().map(rows_of).transpose()?,
        health: out.health.as_ref().map(rows_of).transpose()?,
        scale: match &out.log_scale {
            Some(s) => Some(col(&s.exp()?)?),
            None => None,
        },
        gate: out.gate.as_ref().map(rows_of).transpose()?,
        prior: out.prior.as_ref().map(col).transpose()?,
        disagreement: None,
    })
}

/// The cross-sensor disagreement of `head` on the rows `picks` of `bank`:
/// per sample `|s_rgb - s_depth|`, the steer the RGB input implies (the head
/// with its depth input blanked) against the steer the depth input implies
/// (the depth net), both clamped to [-1, 1] as driving applies them. Two
/// working sensors of one frame agree about the road; an RGB image from
/// elsewhere (swapped) or a depth map from another moment (frozen) is valid
/// on its own but disagrees with the other sensor, which no per-sensor
/// signal can see.
pub fn disagreement(
    head: &FusionHead,
    depth_net: &DepthNet,
    bank: &SensorBank,
    picks: &[(Pick, Pick)],
) -> Result<Vec<f64>> {
    let rgb_picks: Vec<(Pick, Pick)> = picks.iter().map(|&(_, r)| (Pick::Blank, r)).collect();
    let s_rgb = predict(head, bank, &rgb_picks)?.steer;
    let s_depth = predict_depth_net(depth_net, bank, picks)?;
    Ok(s_rgb
        .iter()
        .zip(&s_depth)
        .map(|(a, b)| (a.clamp(-1.0, 1.0) - b.clamp(-1.0, 1.0)).abs())
        .collect())
}

/// The stage-2 depth net (perception + control) on the depth rows of `picks`.
pub fn predict_depth_net(
    net: &DepthNet,
    bank: &SensorBank,
    picks: &[(Pick, Pick)],
) -> Result<Vec<f64>> {
    let x = bank.batch(picks, &Device::Cpu)?;
    Ok(net
        .control(&x.depth)?
        .flatten_all()?
        .to_vec1::<f32>()?
        .into_iter()
        .map(f64::from)
        .collect())
}

fn picks(case: &Case, set: &SetView<'_>) -> Vec<(Pick, Pick)> {
    let n = set.bank.n;
    (0..n)
        .map(|i| match (case.source, case.sensor) {
            (Source::Clean | Source::Weather(_), _) => (Pick::Sample(i), Pick::Sample(i)),
            (Source::Blank, Sensor::Rgb) => (Pick::Sample(i), Pick::Blank),
            (Source::Blank, Sensor::Depth) => (Pick::Blank, Pick::Sample(i)),
            (Source::Swap, _) => (Pick::Sample(i), Pick::Sample((i + n / 2) % n)),
            (Source::Frozen, _) => {
                // Stuck at the first frame of the drive.
                let first = (0..=i)
                    .rev()
                    .take_while(|&j| set.episode[j] == set.episode[i])
                    .last();
                (Pick::Sample(first.unwrap_or(i)), Pick::Sample(i))
            }
            (Source::Slot(s), Sensor::Rgb) => (Pick::Sample(i), Pick::Slot(s, i)),
            (Source::Slot(s), Sensor::Depth) => (Pick::Slot(s, i), Pick::Sample(i)),
        })
        .collect()
}

fn cases(sets: &[SetView<'_>], base: usize) -> Vec<Case> {
    let case = |name: &str, sensor, training, source| Case {
        name: name.into(),
        sensor,
        training,
        source,
    };
    let mut out = vec![case("none", Sensor::Rgb, "-", Source::Clean)];
    out.push(case("depth: blank", Sensor::Depth, "paper", Source::Blank));
    let b = &sets[base];
    for (s, name) in b.bank.depth_slots.iter().enumerate() {
        out.push(Case {
            name: format!("depth: {name}"),
            sensor: Sensor::Depth,
            training: b.depth_training[s],
            source: Source::Slot(s),
        });
        if name == "holes" {
            out.push(case(
                "depth: frozen frame",
                Sensor::Depth,
                "corruption",
                Source::Frozen,
            ));
        }
    }
    out.push(case("RGB: blank", Sensor::Rgb, "paper", Source::Blank));
    out.push(case("RGB: swapped", Sensor::Rgb, "paper", Source::Swap));
    for (k, set) in sets.iter().enumerate() {
        if k != base {
            out.push(Case {
                name: format!("RGB: {}", set.weather),
                sensor: Sensor::Rgb,
                training: "none",
                source: Source::Weather(k),
            });
        }
    }
    for (s, name) in b.bank.rgb_slots.iter().enumerate() {
        out.push(Case {
            name: format!("RGB: {name}"),
            sensor: Sensor::Rgb,
            training: b.rgb_training[s],
            source: Source::Slot(s),
        });
    }
    out
}

/// One status signal: its name, its per-sample vector, and whether the
/// value itself is the score.
type Signal = (String, Vec<Vec<f64>>, bool);

/// Status signals of one head output: `(name, per-sample vector, whether
/// the value itself is the score)`. The health gate's margins are scores
/// as they stand (the gate fires above 0), every other signal is scored by
/// its distance from the clean median (module docs).
fn status_signals(out: &HeadOut) -> Vec<Signal> {
    let mut s: Vec<Signal> = Vec::new();
    if let Some(g) = &out.gate {
        for (k, name) in GATE_SIGNALS.iter().enumerate() {
            s.push(((*name).into(), g.iter().map(|r| vec![r[k]]).collect(), true));
        }
    }
    if let Some(m) = &out.multipliers {
        s.push(("M_D".into(), m.iter().map(|r| vec![r[0]]).collect(), false));
        s.push(("M_E".into(), m.iter().map(|r| vec![r[1]]).collect(), false));
    }
    if let Some(c) = &out.conditional {
        s.push(("C".into(), c.clone(), false));
    }
    if let Some(h) = &out.health {
        for (k, name) in SIGNALS.iter().enumerate() {
            s.push((
                (*name).into(),
                h.iter().map(|r| vec![r[k]]).collect(),
                false,
            ));
        }
    }
    if let Some(b) = &out.scale {
        s.push((
            "scale".into(),
            b.iter().map(|&v| vec![v.ln()]).collect(),
            false,
        ));
    }
    if let Some(d) = &out.disagreement {
        // 0 is full agreement: the value itself is the score.
        s.push((
            DISAGREEMENT.into(),
            d.iter().map(|&v| vec![v]).collect(),
            true,
        ));
    }
    s
}

/// Name of the cross-sensor disagreement in the detection table.
pub const DISAGREEMENT: &str = "disagreement";

/// Names of the gate's two margins in the detection table.
const GATE_SIGNALS: [&str; 2] = ["gate_depth", "gate_rgb"];

/// Fraction of the rows of `margins` whose column `k` is above 0.
fn fired(margins: &[Vec<f64>], k: usize) -> f64 {
    margins.iter().filter(|r| r[k] > 0.0).count() as f64 / margins.len().max(1) as f64
}

/// What a gated head's gate did on `out`'s samples (`None`: no gate).
pub fn gate_share(out: &HeadOut) -> Option<GateShare> {
    let g = out.gate.as_ref()?;
    let prior = out.prior.as_deref().unwrap_or_default();
    Some(GateShare {
        depth: fired(g, 0),
        rgb: fired(g, 1),
        prior: prior.iter().filter(|&&p| p > 0.5).count() as f64 / g.len().max(1) as f64,
    })
}

/// Per-sample distance from the per-column median of `clean`.
fn deviation(clean: &[Vec<f64>], x: &[Vec<f64>]) -> Vec<f64> {
    let dim = clean.first().map_or(0, Vec::len);
    let median: Vec<f64> = (0..dim)
        .map(|k| {
            let mut v: Vec<f64> = clean.iter().map(|r| r[k]).collect();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        })
        .collect();
    x.iter()
        .map(|r| {
            r.iter()
                .zip(&median)
                .map(|(a, m)| (a - m).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .collect()
}

/// Everything the catalogue needs from `evaluate`.
pub struct Inputs<'a> {
    pub sets: Vec<SetView<'a>>,
    /// Index of the training weather's set (the failures' base).
    pub base: usize,
    pub heads: Vec<HeadView<'a>>,
    /// Model entry names, by entry.
    pub models: Vec<String>,
    /// Entry of the RGB-only baseline head, if configured.
    pub rgb_only: Option<usize>,
    pub depth_net: &'a DepthNet,
}

impl Inputs<'_> {
    /// Index in `heads` of the first seed of model entry `e` that `keep`
    /// accepts (the detection, gate and calibration tables score one seed).
    fn first_seed(&self, e: usize, keep: impl Fn(&FusionHead) -> bool) -> Option<usize> {
        self.heads.iter().position(|h| h.entry == e && keep(h.head))
    }
}

/// Builds the catalogue (see the module docs).
pub fn run(inp: &Inputs<'_>) -> Result<Catalogue> {
    let base = &inp.sets[inp.base];
    let cases = cases(&inp.sets, inp.base);
    let set_of = |c: &Case| match c.source {
        Source::Weather(k) => &inp.sets[k],
        _ => base,
    };
    // Every head on every case.
    let mut outs: Vec<Vec<HeadOut>> = Vec::new(); // [case][head]
    for c in &cases {
        let set = set_of(c);
        let p = picks(c, set);
        outs.push(
            inp.heads
                .iter()
                .map(|h| predict(h.head, set.bank, &p))
                .collect::<Result<_>>()?,
        );
    }
    // The cross-sensor disagreement of each entry's first seed (detection
    // scores the first seed only).
    for (ci, c) in cases.iter().enumerate() {
        let set = set_of(c);
        let p = picks(c, set);
        for e in 0..inp.models.len() {
            if let Some(hi) = inp.first_seed(e, |_| true) {
                let d = disagreement(inp.heads[hi].head, inp.depth_net, set.bank, &p)?;
                outs[ci][hi].disagreement = Some(d);
            }
        }
    }
    let mut rows = Vec::new();
    for (ci, c) in cases.iter().enumerate() {
        let set = set_of(c);
        let loss = |steer: &[f64]| huber(steer, &set.targets, 1.0) * 1e3;
        let cells = (0..inp.models.len())
            .filter(|&e| inp.heads.iter().any(|h| h.entry == e))
            .map(|e| {
                let l: Vec<f64> = inp
                    .heads
                    .iter()
                    .zip(&outs[ci])
                    .filter(|(h, _)| h.entry == e)
                    .map(|(_, o)| loss(&o.steer))
                    .collect();
                CatalogueCell {
                    model: inp.models[e].clone(),
                    mean_e3: l.iter().sum::<f64>() / l.len() as f64,
                    std_e3: std_dev(&l),
                }
            })
            .collect();
        // The best single-sensor model on the sensor that still works.
        let clean: Vec<(Pick, Pick)> = (0..set.bank.n)
            .map(|i| (Pick::Sample(i), Pick::Sample(i)))
            .collect();
        let depth_ref =
            || -> Result<f64> { Ok(loss(&predict_depth_net(inp.depth_net, set.bank, &clean)?)) };
        let rgb_ref = || -> Result<Option<f64>> {
            let Some(e) = inp.rgb_only else {
                return Ok(None);
            };
            let l: Vec<f64> = inp
                .heads
                .iter()
                .zip(&outs[0])
                .filter(|(h, _)| h.entry == e)
                .map(|(_, o)| loss(&o.steer))
                .collect();
            Ok((!l.is_empty()).then(|| l.iter().sum::<f64>() / l.len() as f64))
        };
        let (reference, reference_e3) = match (c.source, c.sensor) {
            (Source::Clean, _) => {
                let d = depth_ref()?;
                match rgb_ref()? {
                    Some(r) if r < d => {
                        (Some(inp.models[inp.rgb_only.unwrap_or(0)].clone()), Some(r))
                    }
                    _ => (Some("depth net".to_string()), Some(d)),
                }
            }
            (_, Sensor::Rgb) => (Some("depth net".to_string()), Some(depth_ref()?)),
            (_, Sensor::Depth) => match rgb_ref()? {
                Some(r) => (inp.rgb_only.map(|e| inp.models[e].clone()), Some(r)),
                None => (None, None),
            },
        };
        rows.push(CatalogueRow {
            failure: c.name.clone(),
            sensor: (c.source != Source::Clean).then_some(c.sensor),
            training: c.training.into(),
            samples: set.bank.n,
            reference,
            reference_e3,
            cells,
        });
    }

    // Detection: the first seed of each model entry with status signals.
    let mut signals = Vec::new();
    let mut sig_index = Vec::new(); // (head index, signal index in status_signals)
    for e in 0..inp.models.len() {
        if let Some(hi) = inp.first_seed(e, |_| true) {
            for (k, (name, _, _)) in status_signals(&outs[0][hi]).iter().enumerate() {
                signals.push(format!("{}: {name}", inp.models[e]));
                sig_index.push((hi, k));
            }
        }
    }
    // Each detector's clean signal and clean scores once, and each case's
    // signals once per head (the same values as computed per detector).
    let col = |x: &[Vec<f64>]| -> Vec<f64> { x.iter().map(|r| r[0]).collect() };
    let mut clean_signals: Vec<Option<Vec<Signal>>> = vec![None; inp.heads.len()];
    for &(hi, _) in &sig_index {
        clean_signals[hi].get_or_insert_with(|| status_signals(&outs[0][hi]));
    }
    let negatives: Vec<Vec<f64>> = sig_index
        .iter()
        .map(|&(hi, k)| {
            let (_, clean, raw) = &clean_signals[hi].as_ref().expect("filled above")[k];
            if *raw {
                col(clean)
            } else {
                deviation(clean, clean)
            }
        })
        .collect();
    let mut detection = Vec::new();
    for (ci, c) in cases.iter().enumerate().skip(1) {
        let failed_signals: Vec<Option<Vec<Signal>>> = clean_signals
            .iter()
            .enumerate()
            .map(|(hi, used)| used.as_ref().map(|_| status_signals(&outs[ci][hi])))
            .collect();
        let auroc_row = sig_index
            .iter()
            .zip(&negatives)
            .map(|(&(hi, k), negative)| {
                let (_, clean, raw) = &clean_signals[hi].as_ref().expect("filled above")[k];
                let failed = &failed_signals[hi].as_ref().expect("same heads")[k].1;
                if *raw {
                    auroc(negative, &col(failed))
                } else {
                    auroc(negative, &deviation(clean, failed))
                }
            })
            .collect();
        detection.push(DetectionRow {
            failure: c.name.clone(),
            sensor: c.sensor,
            training: c.training.into(),
            auroc: auroc_row,
        });
    }

    // How often the gate of each gated head's first seed fires, per case
    // ("none": its false alarms on the clean test set).
    let mut gate = Vec::new();
    for e in 0..inp.models.len() {
        let Some(hi) = inp.first_seed(e, FusionHead::has_gate) else {
            continue;
        };
        for (ci, c) in cases.iter().enumerate() {
            let out = &outs[ci][hi];
            let Some(share) = gate_share(out) else {
                continue;
            };
            gate.push(GateRate {
                model: inp.models[e].clone(),
                failure: c.name.clone(),
                samples: out.steer.len(),
                depth: share.depth,
                rgb: share.rgb,
                prior: share.prior,
            });
        }
    }

    // Calibration of every certainty head's first seed.
    let mut calibration = Vec::new();
    for e in 0..inp.models.len() {
        let Some(hi) = inp.first_seed(e, FusionHead::has_certainty) else {
            continue;
        };
        let mut cell = |weather: &str, condition: &str, out: &HeadOut, targets: &[f64]| {
            let Some(b) = &out.scale else { return };
            let n = targets.len().max(1) as f64;
            calibration.push(CalibrationCell {
                model: inp.models[e].clone(),
                weather: weather.into(),
                condition: condition.into(),
                samples: targets.len(),
                coverage_50: laplace_coverage(&out.steer, b, targets, 0.5),
                coverage_90: laplace_coverage(&out.steer, b, targets, 0.9),
                mean_scale_e3: b.iter().sum::<f64>() / n * 1e3,
                mean_abs_error_e3: out
                    .steer
                    .iter()
                    .zip(targets)
                    .map(|(p, t)| (p - t).abs())
                    .sum::<f64>()
                    / n
                    * 1e3,
            });
        };
        for set in &inp.sets {
            let n = set.bank.n;
            for (cond, f) in [
                ("both", (false, false)),
                ("depth-only", (false, true)),
                ("rgb-only", (true, false)),
            ] {
                let p: Vec<(Pick, Pick)> = (0..n)
                    .map(|i| {
                        (
                            if f.0 { Pick::Blank } else { Pick::Sample(i) },
                            if f.1 { Pick::Blank } else { Pick::Sample(i) },
                        )
                    })
                    .collect();
                let out = predict(inp.heads[hi].head, set.bank, &p)?;
                cell(&set.weather, cond, &out, &set.targets);
            }
        }
        for (ci, c) in cases.iter().enumerate().skip(1) {
            if matches!(c.source, Source::Weather(_)) {
                continue; // "both" of that weather, above
            }
            cell(&base.weather, &c.name, &outs[ci][hi], &base.targets);
        }
    }
    Ok(Catalogue {
        base_weather: base.weather.clone(),
        models: inp
            .models
            .iter()
            .enumerate()
            .filter(|(e, _)| inp.heads.iter().any(|h| h.entry == *e))
            .map(|(_, m)| m.clone())
            .collect(),
        rows,
        signals,
        detection,
        calibration,
        gate,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deviation_is_the_distance_from_the_clean_median() {
        let clean = vec![vec![0.0, 1.0], vec![1.0, 1.0], vec![2.0, 1.0]];
        let d = deviation(&clean, &[vec![4.0, 4.0], vec![1.0, 1.0]]);
        assert!((d[0] - (9.0f64 + 9.0).sqrt()).abs() < 1e-12);
        assert_eq!(d[1], 0.0);
    }
}
