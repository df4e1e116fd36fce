//! The heads' and producers' predictions on the decoded test sets: steering
//! (and the multipliers of multiplier heads) under a sensor configuration,
//! and the seg net's classes.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use super::artifacts::{Producers, TestSet};
use super::catalogue;
use super::metrics::Confusion;
use super::report::GateShare;
use crate::config::eval::Sensors;
use crate::error::{Error, Result};
use crate::features::bank::{decoder_classes, Pick};
use crate::models::FusionHead;

/// Steering predictions, for multiplier heads `[M_D, M_E]` per sample, and
/// for gated heads what the gate did.
pub type Prediction = (Vec<f64>, Option<Vec<[f64; 2]>>, Option<GateShare>);
/// Keyed by (model entry, seed, test set, sensors).
pub type Predictions = BTreeMap<(usize, u64, usize, Sensors), Prediction>;

/// Head inputs of every sample of `set` for `sensors`.
pub fn rows(n: usize, sensors: Sensors) -> Vec<(Pick, Pick)> {
    (0..n)
        .map(|i| {
            let d = if sensors.depth_works() {
                Pick::Sample(i)
            } else {
                Pick::Blank
            };
            let e = if sensors.rgb_works() {
                Pick::Sample(i)
            } else {
                Pick::Blank
            };
            (d, e)
        })
        .collect()
}

/// Predictions (and multipliers) of `head` on `set` under `sensors`.
pub fn predict(head: &FusionHead, set: &TestSet, sensors: Sensors) -> Result<Prediction> {
    let out = catalogue::predict(head, &set.bank, &rows(set.bank.n, sensors))?;
    let gate = catalogue::gate_share(&out);
    let mult = out
        .multipliers
        .map(|m| m.into_iter().map(|r| [r[0], r[1]]).collect());
    Ok((out.steer, mult, gate))
}

/// Refuses to let a non-finite prediction into a report: it names the
/// weights file that gave it (finite weights can still overflow), the test
/// set, the sample and the sensor configuration.
pub fn check_finite(pred: &[f64], weights: &Path, set: &TestSet, sensors: Sensors) -> Result<()> {
    match pred.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(Error::weights(
            weights,
            format!(
                "non-finite prediction ({}) for sample {i} of {} with sensors {}; no report written",
                pred[i],
                set.path.display(),
                sensors.name()
            ),
        )),
        None => Ok(()),
    }
}

/// The stage-2 depth net itself (perception + control) as the depth-only baseline.
pub fn predict_depth_net(p: &Producers, set: &TestSet, sensors: Sensors) -> Result<Vec<f64>> {
    catalogue::predict_depth_net(&p.depth, &set.bank, &rows(set.bank.n, sensors))
}

pub fn targets(set: &TestSet) -> Vec<f64> {
    set.images.steer.iter().map(|&s| f64::from(s)).collect()
}

/// The seg net's classes of every clean sample of `set`, against its labels,
/// and those of the samples `keep`. The decoder's classes of the bank's
/// embeddings (`SegNet::embed`, the ones the heads see): those the bank
/// kept from its entropy probe's decoder pass when it was built
/// ([`crate::features::bank::SensorBank::classes`]), else the decoder runs
/// again on the stored embeddings; `batch` must be the bank's extraction
/// batch, so that the decoder sees the same batches as the bank's entropy
/// probe, and both ways give the same classes.
pub fn segment_set(
    p: &Producers,
    set: &TestSet,
    classes: usize,
    batch: usize,
    keep: &[usize],
) -> Result<(Confusion, Vec<Vec<u8>>)> {
    let mut confusion = Confusion::new(classes);
    let mut kept = Vec::new();
    let px = set.images.side * set.images.side;
    let all: Vec<usize> = (0..set.images.n).collect();
    let rows = &set.bank.rgb;
    let stored = &set.bank.classes;
    let have_classes = stored.len() == set.images.n * px;
    for idx in all.chunks(batch.max(1)) {
        let (first, b) = (idx[0], idx.len());
        let decoded;
        let pred: &[u8] = if have_classes {
            &stored[first * px..(first + b) * px]
        } else {
            let e = Tensor::from_slice(
                &rows.values[first * rows.dim..(first + b) * rows.dim],
                (b, rows.dim),
                &Device::Cpu,
            )?; // [B, 64]
            decoded = decoder_classes(&p.seg.decode(&e)?)?; // [B * H * W]
            &decoded
        };
        for (k, &i) in idx.iter().enumerate() {
            let truth = &set.images.labels[i * px..(i + 1) * px];
            let guess = &pred[k * px..(k + 1) * px];
            confusion.add(truth, guess);
            if keep.contains(&i) {
                kept.push(guess.to_vec());
            }
        }
    }
    Ok((confusion, kept))
}
