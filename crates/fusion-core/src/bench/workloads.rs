//! The measured workloads: models built and initialised from a seed, synthetic
//! batches drawn from [`fusion_sim::Rng`], one closure per training step.

use candle_core::{Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use fusion_sim::Rng;

use super::report::{CellResult, LatencyResult, Stage, ThreadRun};
use super::timing::measure;
use super::BenchOptions;
use crate::error::{Error, Result};
use crate::features::bank::{probe_rows, rgb_probes};
use crate::models::{
    build_initialised, DepthNet, DepthNetConfig, FusionConfig, FusionHead, SegNet, SegNetConfig,
};
use crate::ops::Kernels;
use crate::reporter::Reporter;
use crate::train::{huber, AdamW, AdamWConfig};

/// Number of segmentation classes (the default label remap).
pub const N_CLASSES: usize = 8;
/// Side of every input image.
pub const SIDE: usize = 128;

/// Builds a model in a fresh `VarMap`, initialised from `seed`.
pub fn build<T>(
    seed: u64,
    f: impl FnOnce(VarBuilder) -> candle_core::Result<T>,
) -> Result<(VarMap, T)> {
    Ok(build_initialised(&mut Rng::new(seed), f)?)
}

pub fn uniform(rng: &mut Rng, shape: &[usize], lo: f64, hi: f64) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.range(lo, hi) as f32).collect();
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?)
}

pub fn normal(rng: &mut Rng, shape: &[usize]) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?)
}

/// `[B, 128, 128]` u8 class ids `< 8`.
pub fn class_ids(rng: &mut Rng, b: usize) -> Result<Tensor> {
    let v: Vec<u8> = (0..b * SIDE * SIDE)
        .map(|_| rng.below(N_CLASSES) as u8)
        .collect();
    Ok(Tensor::from_vec(v, (b, SIDE, SIDE), &Device::Cpu)?)
}

fn seg_config(kernels: Kernels) -> SegNetConfig {
    SegNetConfig {
        n_classes: N_CLASSES,
        kernels,
        ..Default::default()
    }
}

fn depth_config(kernels: Kernels) -> DepthNetConfig {
    DepthNetConfig {
        kernels,
        ..Default::default()
    }
}

/// FLOPs of one training step of `stage` at batch `b` on the bench's
/// models ([`super::roofline::seg_flops`]); `None` for a stage that is not
/// counted (the fusion head).
pub fn train_step_flops(stage: Stage, b: usize) -> Option<f64> {
    let per_sample = match stage {
        Stage::Seg => super::roofline::seg_flops(&seg_config(Kernels::default())),
        Stage::Depth => super::roofline::depth_flops(&depth_config(Kernels::default()))?,
        Stage::Fusion | Stage::FusionInfer | Stage::HealthInfer | Stage::Serve => return None,
    };
    Some(per_sample * b as f64)
}

/// A training step: forward + loss + backward + AdamW step; returns the loss.
pub type StepFn = Box<dyn FnMut() -> Result<f32>>;

/// The training step of `stage` on one fixed synthetic batch of size `b`.
pub fn train_step(stage: Stage, b: usize, seed: u64, kernels: Kernels) -> Result<StepFn> {
    let mut rng = Rng::derive(seed, 1000 + b as u64);
    let opt_cfg = AdamWConfig::default();
    Ok(match stage {
        Stage::Depth => {
            let (vm, net) = build(seed, |vb| DepthNet::new(&depth_config(kernels), vb))?;
            let x = uniform(&mut rng, &[b, 1, SIDE, SIDE], 0.0, 1.0)?;
            let y = uniform(&mut rng, &[b, 1], -1.0, 1.0)?;
            // As fusion-train: the input statistics are constants.
            let mut opt =
                AdamW::from_varmap_where(&vm, opt_cfg, crate::models::fusion::is_trained)?;
            Box::new(move || {
                let loss = huber(&net.forward(&x)?, &y)?; // [B, 1] vs [B, 1] -> []
                opt.backward_step(&loss)?;
                Ok(loss.to_scalar::<f32>()?)
            })
        }
        Stage::Seg => {
            let (vm, net) = build(seed, |vb| SegNet::new(&seg_config(kernels), vb))?;
            let x = uniform(&mut rng, &[b, 3, SIDE, SIDE], 0.0, 1.0)?;
            let t = class_ids(&mut rng, b)?;
            let mut opt = AdamW::from_varmap(&vm, opt_cfg)?;
            // As seg-train: the fused step where it applies, else the graph.
            Box::new(move || opt.apply(net.train_loss(&x, &t, None)?))
        }
        Stage::Fusion => {
            let (vm, head) = build(seed, |vb| FusionHead::new(&FusionConfig::default(), vb))?;
            let d = normal(&mut rng, &[b, 5])?;
            let e = normal(&mut rng, &[b, 64])?;
            let y = uniform(&mut rng, &[b, 1], -1.0, 1.0)?;
            // As fusion-train: the input statistics are constants.
            let mut opt =
                AdamW::from_varmap_where(&vm, opt_cfg, crate::models::fusion::is_trained)?;
            Box::new(move || {
                let loss = huber(&head.forward(&d, &e)?, &y)?; // ([B,5], [B,64]) -> [B,1] -> []
                opt.backward_step(&loss)?;
                Ok(loss.to_scalar::<f32>()?)
            })
        }
        Stage::FusionInfer | Stage::HealthInfer | Stage::Serve => {
            return Err(Error::flag(
                "stages",
                format!(
                    "{} is a latency measurement, not a training step",
                    stage.name()
                ),
            ))
        }
    })
}

/// The three networks of the fusion step. The seg net and depth net are
/// detached copies (inference records no autograd graph for them); the head's
/// weights stay variables (a graph of a few nodes).
pub struct FusionModels {
    pub seg: SegNet,
    pub depth: DepthNet,
    pub head: FusionHead,
    pub vms: [VarMap; 3],
}

impl FusionModels {
    pub fn new(seed: u64, kernels: Kernels) -> Result<Self> {
        let (vm_s, seg) = build(seed, |vb| SegNet::new(&seg_config(kernels), vb))?;
        let (vm_d, depth) = build(seed + 1, |vb| DepthNet::new(&depth_config(kernels), vb))?;
        let (seg, depth) = (seg.detached(), depth.detached());
        let (vm_h, head) = build(seed + 2, |vb| FusionHead::new(&FusionConfig::default(), vb))?;
        Ok(Self {
            seg,
            depth,
            head,
            vms: [vm_s, vm_d, vm_h],
        })
    }

    /// `rgb [B, 3, 128, 128]`, `depth [B, 1, 128, 128]` -> steer `[B, 1]`.
    pub fn step(&self, rgb: &Tensor, depth: &Tensor) -> Result<Tensor> {
        let e = self.seg.encode(rgb)?; // -> [B, 64]
        let d = self.depth.features(depth)?; // -> [B, 5]
        Ok(self.head.forward(&d, &e)?) // -> [B, 1]
    }
}

/// The shipped gated health head (`configs/*/fusion-health-gate.toml`:
/// S = 16, certainty, the gate with its depth-net fallback) and the
/// producers its health signals need (the seg decoder, for the entropy).
pub struct HealthModels {
    pub seg: SegNet,
    pub depth: DepthNet,
    pub head: FusionHead,
    /// The three nets' variables (seg, depth, head), for `--export-dir`.
    pub vms: [VarMap; 3],
}

/// The head config of `configs/*/fusion-health-gate.toml`.
pub fn health_config() -> FusionConfig {
    FusionConfig {
        mode: crate::models::FusionMode::HealthConditional,
        cond_size: 16,
        certainty: true,
        gate_false_alarm: Some(0.005),
        path_blend: Some(crate::models::fusion::PathBlend::Validation),
        ..Default::default()
    }
}

/// The path blend's fused weight of the benchmarked health head: any weight
/// below 1 runs both paths (fusion-train fits it; the cost is the same for
/// every such value). The PyTorch twin sets the same.
pub const BENCH_FUSED_WEIGHT: f32 = 0.75;

impl HealthModels {
    /// Seeded random weights; the health constants keep their neutral
    /// initial values (the cost of every operation is the same).
    pub fn new(seed: u64, kernels: Kernels) -> Result<Self> {
        let (vm_s, seg) = build(seed, |vb| SegNet::new(&seg_config(kernels), vb))?;
        let (vm_d, depth) = build(seed + 1, |vb| DepthNet::new(&depth_config(kernels), vb))?;
        let (vm_h, head) = build(seed + 2, |vb| FusionHead::new(&health_config(), vb))?;
        head.set_fused_weight(&vm_h, BENCH_FUSED_WEIGHT)?;
        Ok(Self {
            seg: seg.detached(),
            depth: depth.detached(),
            head,
            vms: [vm_s, vm_d, vm_h],
        })
    }

    /// One frame, as `eval::policy::steer_frame` computes it: embedding,
    /// decoder entropy, depth features and fractions, then the head
    /// (Mahalanobis distances, gate, fallback, certainty). `[1, 1]` steer.
    pub fn step(&self, rgb: &Tensor, depth: &Tensor) -> Result<Tensor> {
        let (d, e, q) = self.inputs(rgb, depth)?;
        Ok(self.head.forward_with_probes(&d, &e, Some(&q))?.steer)
    }

    /// The head's inputs of a batch: depth features `[B, 5]`, embedding
    /// `[B, 64]` and probes `[B, 99]` (entropy, appearance statistics,
    /// invalid and far fractions), as features::bank computes them.
    pub fn inputs(&self, rgb: &Tensor, depth: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        // [B, 3, 128, 128] -> [B, 64] and [B * 97] (entropy, appearance statistics)
        let (e, q_rgb) = rgb_probes(&self.seg, rgb)?;
        let d = self.depth.features(depth)?; // [B, 1, 128, 128] -> [B, 5]
        let maps = depth.flatten_from(1)?.to_vec2::<f32>()?;
        let q_depth: Vec<[f32; 2]> = maps
            .iter()
            .map(|m| crate::models::health::depth_probes(m))
            .collect();
        let rows = q_rgb
            .chunks(crate::models::health::RGB_PROBES)
            .zip(&q_depth)
            .map(|(rgb, depth)| (rgb, depth.as_slice()));
        Ok((d, e, probe_rows(rows, &Device::Cpu)?))
    }
}

/// Batch-1 latency of `step` on one fixed synthetic frame.
fn batch1_latency(
    options: &BenchOptions,
    threads: usize,
    step: impl Fn(&Tensor, &Tensor) -> Result<Tensor>,
) -> Result<LatencyResult> {
    let mut rng = Rng::derive(options.seed, 7);
    let rgb = uniform(&mut rng, &[1, 3, SIDE, SIDE], 0.0, 1.0)?;
    let depth = uniform(&mut rng, &[1, 1, SIDE, SIDE], 0.0, 1.0)?;
    let t = measure(
        options.warmup,
        options.seconds,
        options.latency_runs,
        || {
            step(&rgb, &depth)?
                .to_vec2::<f32>()
                .map(|_| ())
                .map_err(Error::from)
        },
    )?;
    Ok(LatencyResult::from_timing(threads, &t))
}

/// Every measurement of `options` in this process, which runs `threads` threads.
pub fn run_all(
    options: &BenchOptions,
    threads: usize,
    kernels: Kernels,
    reporter: &Reporter,
) -> Result<ThreadRun> {
    let mut cells = Vec::new();
    for &stage in &options.stages {
        if !Stage::TRAIN.contains(&stage) {
            continue;
        }
        for &b in &options.batches {
            let mut step = train_step(stage, b, options.seed, kernels)?;
            let t = measure(options.warmup, options.seconds, options.min_steps, || {
                step().map(|_| ())
            })?;
            let mut cell = CellResult::from_timing(stage, b, threads, &t);
            cell.flops_per_step = train_step_flops(stage, b);
            reporter.status(format!(
                "  {:<8} {kernels:?} batch {:>4}  threads {threads}  {:>9.1} samples/s  ({} steps)",
                stage.name(),
                b,
                cell.samples_per_s,
                cell.steps
            ));
            cells.push(cell);
        }
    }
    let report = |name: &str, l: &LatencyResult| {
        reporter.status(format!(
            "  {name} {kernels:?} batch    1  threads {threads}  median {:.3} ms  p90 {:.3} ms  ({} runs)",
            l.median_ms, l.p90_ms, l.runs
        ));
    };
    let latency = if options.stages.contains(&Stage::FusionInfer) {
        let models = FusionModels::new(options.seed, kernels)?;
        let l = batch1_latency(options, threads, |r, d| models.step(r, d))?;
        report("fusion-infer", &l);
        Some(l)
    } else {
        None
    };
    let health_latency = if options.stages.contains(&Stage::HealthInfer) {
        let models = HealthModels::new(options.seed, kernels)?;
        let l = batch1_latency(options, threads, |r, d| models.step(r, d))?;
        report("health-infer", &l);
        Some(l)
    } else {
        None
    };
    Ok(ThreadRun {
        framework: "candle".into(),
        version: "candle 0.11.1".into(),
        threads,
        reported_threads: candle_core::utils::get_num_threads(),
        kernels: Some(kernels),
        cells,
        latency,
        health_latency,
        // The policy server's round trips: filled in by `bench::run_worker`.
        serve: Vec::new(),
        peak: super::roofline::measure_peak(threads),
    })
}
