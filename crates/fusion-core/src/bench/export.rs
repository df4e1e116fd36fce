//! `--export-dir`: weights, an input and our outputs, so that
//! `scripts/bench/torch_bench.py --check DIR` can load our files strictly into
//! the PyTorch modules and compare forward outputs (to 1e-4).
//!
//! Files: `seg.safetensors`, `depth.safetensors`, `fusion.safetensors` (weight
//! files as the stages write them) and `io.safetensors` with
//! `rgb [2, 3, 128, 128]`, `depth [2, 1, 128, 128]`, `seg_embedding [2, 64]`,
//! `seg_logits [2, 8, 128, 128]`, `depth_features [2, 5]`, `depth_steer [2, 1]`,
//! `fusion_steer [2, 1]` (the head on our own features); and the gated
//! health head (`configs/*/fusion-health-gate.toml`) as `health.safetensors`
//! with `health_rgb [16, 3, 128, 128]`, `health_depth [16, 1, 128, 128]`, its
//! inputs `health_depth_features [16, 5]`, `health_embedding [16, 64]`,
//! `health_probes [16, 99]`, and outputs `health_steer [16, 1]`,
//! `health_log_scale [16, 1]` and `health_gate_margin [16, 2]` (depth, RGB:
//! gate score minus threshold).
//!
//! The health head's constants are set so that every path of its forward
//! runs: Mahalanobis precisions `0.5 I`, seeded random means and fallback
//! weights, signal scales that let the distances (not the untrained
//! decoder's near-constant entropy) decide, frames of sixteen brightness
//! levels, each gate's threshold halfway between the middle two of its
//! scores over the batch (so some frames are gated, none on the threshold),
//! the depth gate's clean median one unit below its threshold and the RGB
//! gate's placed so that, of the frames with both gated, the double-failure
//! rule keeps the RGB of some and hands others to the depth net. Export
//! refuses a batch in which a gate combination (none, depth, RGB, both) or
//! an outcome of the rule does not occur.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Module, Tensor};
use fusion_sim::Rng;

use super::workloads::{uniform, FusionModels, HealthModels, SIDE};
use crate::error::{Error, Result};
use crate::train::save_weights;

/// Writes the export files into `dir` (created if missing).
pub fn export(dir: &Path, seed: u64) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let m = FusionModels::new(seed, crate::ops::Kernels::Fused)?;
    let [vm_s, vm_d, vm_h] = &m.vms;
    for (name, vm, stage) in [
        ("seg.safetensors", vm_s, "seg"),
        ("depth.safetensors", vm_d, "depth"),
        ("fusion.safetensors", vm_h, "fusion"),
    ] {
        let meta = HashMap::from([("stage".to_string(), stage.to_string())]);
        save_weights(&dir.join(name), vm, meta)?;
    }
    let mut rng = Rng::derive(seed, 99);
    let b = 2;
    let rgb = uniform(&mut rng, &[b, 3, SIDE, SIDE], 0.0, 1.0)?;
    let depth = uniform(&mut rng, &[b, 1, SIDE, SIDE], 0.0, 1.0)?;
    let seg_embedding = m.seg.encode(&rgb)?;
    let seg_logits = m.seg.forward(&rgb)?;
    let depth_features = m.depth.features(&depth)?;
    let depth_steer = m.depth.forward(&depth)?;
    let fusion_steer = m.head.forward(&depth_features, &seg_embedding)?;
    let tensors: HashMap<String, Tensor> = [
        ("rgb", rgb),
        ("depth", depth),
        ("seg_embedding", seg_embedding),
        ("seg_logits", seg_logits),
        ("depth_features", depth_features),
        ("depth_steer", depth_steer),
        ("fusion_steer", fusion_steer),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let mut tensors = tensors;
    tensors.extend(export_health(dir, seed)?);
    let path = dir.join("io.safetensors");
    candle_core::safetensors::save(&tensors, &path)?;
    Ok(())
}

/// Sets a variable of `vm` to `value` (same shape).
fn set(vm: &candle_nn::VarMap, name: &str, value: &Tensor) -> Result<()> {
    let data = vm.data().lock().expect("varmap lock");
    let var = data
        .get(name)
        .ok_or_else(|| Error::Compute(format!("export: the health head has no tensor {name}")))?;
    Ok(var.set(value)?)
}

/// The exported gate's prior steer: a value no other path of the batch gives.
const PRIOR_STEER: f32 = 0.125;

/// The gated health head's file and its inputs and outputs (module docs).
fn export_health(dir: &Path, seed: u64) -> Result<Vec<(String, Tensor)>> {
    let m = HealthModels::new(seed, crate::ops::Kernels::Fused)?;
    let vm = &m.vms[2];
    let mut rng = Rng::derive(seed, 98);
    let names: Vec<(String, Vec<usize>)> = {
        let data = vm.data().lock().expect("varmap lock");
        let mut v: Vec<_> = data
            .iter()
            .map(|(k, var)| (k.clone(), var.as_tensor().dims().to_vec()))
            .collect();
        v.sort();
        v
    };
    for (name, dims) in &names {
        let value = if name.ends_with(".precision") {
            (Tensor::eye(dims[0], candle_core::DType::F32, &candle_core::Device::Cpu)? * 0.5)?
        } else if name.starts_with("health.gate.fallback.") || name == "health.cross.weight" {
            uniform(&mut rng, dims, -0.5, 0.5)?
        } else if name.starts_with("health.")
            && name.ends_with(".mean")
            && name != "health.signals.mean"
        {
            uniform(&mut rng, dims, -0.1, 0.1)?
        } else {
            continue;
        };
        set(vm, name, &value)?;
    }
    // The untrained decoder's entropy is ~ln(8) on every image: scale it out
    // of the RGB gate score; the untrained nets' distances are ~1e-2: scale
    // them up; and give the frames different brightness, so that the
    // Mahalanobis and appearance signals decide which are gated.
    // Signals: rgb_mahalanobis, seg_entropy, rgb_appearance,
    // depth_mahalanobis, depth_invalid, depth_far, cross_sensor.
    let std = [0.01f32, 100.0, 0.01, 0.01, 1.0, 1.0, 0.01];
    set(
        vm,
        "health.signals.std",
        &Tensor::new(&std, &candle_core::Device::Cpu)?,
    )?;
    let b = 16;
    let brightness: Vec<f32> = (0..b).map(|i| (i + 1) as f32 / b as f32).collect();
    let rgb = uniform(&mut rng, &[b, 3, SIDE, SIDE], 0.0, 1.0)?.broadcast_mul(
        &Tensor::from_vec(brightness, (b, 1, 1, 1), &candle_core::Device::Cpu)?,
    )?;
    let depth = uniform(&mut rng, &[b, 1, SIDE, SIDE], 0.0, 1.0)?;
    let (d, e, q) = m.inputs(&rgb, &depth)?;
    let scores = m.head.gate_scores(&d, &e, &q)?.to_vec2::<f32>()?; // [B, 2]: depth, RGB
    let median = |col: usize| {
        let mut v: Vec<f32> = scores.iter().map(|r| r[col]).collect();
        v.sort_by(f32::total_cmp);
        // Halfway between two frames' scores: no frame sits on the threshold,
        // where float-order noise between the frameworks could flip its gate.
        (v[v.len() / 2 - 1] + v[v.len() / 2]) / 2.0
    };
    let (t_depth, t_rgb) = (median(0), median(1));
    // The double-failure rule keeps the RGB of a frame with both gated when
    // (s_rgb - t_rgb) / spread_rgb < (s_depth - t_depth) / spread_depth: with
    // spread_depth = 1, when the ratio of the two margins is below spread_rgb.
    // spread_rgb between the smallest and largest ratio gives both outcomes.
    let ratios: Vec<f32> = scores
        .iter()
        .filter(|r| r[0] > t_depth && r[1] > t_rgb)
        .map(|r| (r[1] - t_rgb) / (r[0] - t_depth))
        .collect();
    let (lo, hi) = ratios
        .iter()
        .fold((f32::MAX, f32::MIN), |(lo, hi), &r| (lo.min(r), hi.max(r)));
    let covered = (0..4).all(|k| {
        scores
            .iter()
            .any(|r| usize::from(r[0] > t_depth) + 2 * usize::from(r[1] > t_rgb) == k)
    });
    if !covered || ratios.len() < 2 || lo * 1.01 >= hi {
        return Err(Error::Compute(format!(
            "export: the health batch does not cover every gate path (none, depth, RGB, both; both: RGB kept, depth net): {} frames with both gated, margin ratios {ratios:?}",
            ratios.len()
        )));
    }
    let rgb_spread = (lo * hi).sqrt();
    // One doubly gated frame with no sensor to trust (the prior steers it):
    // of the sensor the double-failure rule trusts on two or more doubly gated
    // frames, the blank score is the highest such frame's score; the other
    // sensor is never as far out as its blank. Every other doubly gated
    // frame keeps its trusted sensor.
    let trusted: Vec<(usize, f32)> = scores
        .iter()
        .filter(|r| r[0] > t_depth && r[1] > t_rgb)
        .map(|r| {
            let rgb = (r[1] - t_rgb) / rgb_spread < r[0] - t_depth;
            if rgb {
                (1, r[1])
            } else {
                (0, r[0])
            }
        })
        .collect();
    let Some(side) = (0..2).find(|&c| trusted.iter().filter(|t| t.0 == c).count() >= 2) else {
        return Err(Error::Compute(format!(
            "export: no sensor is trusted on two doubly gated frames ({trusted:?}): the prior's path cannot be covered"
        )));
    };
    let highest = trusted
        .iter()
        .filter(|t| t.0 == side)
        .map(|t| t.1)
        .fold(f32::MIN, f32::max);
    let blank_score = |c: usize| if c == side { highest } else { f32::MAX };
    let dev = candle_core::Device::Cpu;
    for (name, value) in [
        ("health.gate.depth.threshold", t_depth),
        ("health.gate.rgb.threshold", t_rgb),
        ("health.gate.depth.median", t_depth - 1.0),
        ("health.gate.rgb.median", t_rgb - rgb_spread),
        ("health.gate.depth.blank_score", blank_score(0)),
        ("health.gate.rgb.blank_score", blank_score(1)),
        ("health.gate.prior_steer", PRIOR_STEER),
    ] {
        set(vm, name, &Tensor::new(&[value], &dev)?)?;
    }
    let out = m.head.forward_with_probes(&d, &e, Some(&q))?;
    if !out
        .steer
        .flatten_all()?
        .to_vec1::<f32>()?
        .contains(&PRIOR_STEER)
    {
        return Err(Error::Compute(
            "export: no frame of the health batch has no sensor to trust (the prior's path)".into(),
        ));
    }
    let log_scale = out
        .log_scale
        .ok_or_else(|| Error::Compute("export: the health head has no certainty".into()))?;
    let margin = out
        .gate
        .ok_or_else(|| Error::Compute("export: the health head has no gate".into()))?;
    let meta = HashMap::from([("stage".to_string(), "fusion".to_string())]);
    save_weights(&dir.join("health.safetensors"), vm, meta)?;
    Ok([
        ("health_rgb", rgb),
        ("health_depth", depth),
        ("health_depth_features", d),
        ("health_embedding", e),
        ("health_probes", q),
        ("health_steer", out.steer),
        ("health_log_scale", log_scale),
        ("health_gate_margin", margin),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect())
}
