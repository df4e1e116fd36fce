//! Result records (the JSON schema shared with `scripts/bench/torch_bench.py`)
//! and the aligned table.

use std::fmt::Write as _;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::timing::Timing;
use super::BenchOptions;
use crate::error::Result;

/// One measurement kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Stage {
    /// Depth net training step.
    Depth,
    /// Segmentation net training step.
    Seg,
    /// Conditional fusion head training step on cached features.
    Fusion,
    /// Batch-1 latency of the full fusion step.
    FusionInfer,
    /// Batch-1 latency of the gated health head's step with its health
    /// signals (seg decoder entropy, Mahalanobis distances, depth fractions).
    HealthInfer,
    /// Batch-1 round trip of one frame through the policy server (candle only).
    Serve,
}

impl Stage {
    pub const ALL: [Stage; 6] = [
        Stage::Depth,
        Stage::Seg,
        Stage::Fusion,
        Stage::FusionInfer,
        Stage::HealthInfer,
        Stage::Serve,
    ];
    pub const TRAIN: [Stage; 3] = [Stage::Depth, Stage::Seg, Stage::Fusion];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Depth => "depth",
            Stage::Seg => "seg",
            Stage::Fusion => "fusion",
            Stage::FusionInfer => "fusion-infer",
            Stage::HealthInfer => "health-infer",
            Stage::Serve => "serve",
        }
    }

    pub fn parse(text: &str) -> Option<Stage> {
        Stage::ALL.into_iter().find(|s| s.name() == text)
    }
}

/// One training measurement.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CellResult {
    pub stage: Stage,
    pub batch: usize,
    pub threads: usize,
    pub samples_per_s: f64,
    pub steps: usize,
    pub warmup_steps: usize,
    pub total_s: f64,
    pub step_ms_median: f64,
    pub step_ms_p90: f64,
    /// The step's FLOPs as `super::workloads::train_step_flops` counts them
    /// (absent for torch and for uncounted stages).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flops_per_step: Option<f64>,
}

impl CellResult {
    pub fn from_timing(stage: Stage, batch: usize, threads: usize, t: &Timing) -> Self {
        Self {
            stage,
            batch,
            threads,
            samples_per_s: (batch * t.steps()) as f64 / t.total_s,
            steps: t.steps(),
            warmup_steps: t.warmup_steps,
            total_s: t.total_s,
            step_ms_median: t.quantile(0.5) * 1e3,
            step_ms_p90: t.quantile(0.9) * 1e3,
            flops_per_step: None,
        }
    }
}

/// Batch-1 latency of the full fusion step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LatencyResult {
    pub threads: usize,
    pub median_ms: f64,
    pub p90_ms: f64,
    pub runs: usize,
    pub warmup_runs: usize,
}

impl LatencyResult {
    pub fn from_timing(threads: usize, t: &Timing) -> Self {
        Self {
            threads,
            median_ms: t.quantile(0.5) * 1e3,
            p90_ms: t.quantile(0.9) * 1e3,
            runs: t.steps(),
            warmup_runs: t.warmup_steps,
        }
    }
}

/// Batch-1 round trip of a frame through the policy server over one transport.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ServeLatency {
    /// `tcp` (loopback) or `unix`.
    pub transport: String,
    /// Client-side: request written to reply read.
    pub latency: LatencyResult,
    /// Median of the server's own `server_us` (decoding and inference), ms.
    pub server_ms_median: f64,
}

/// Everything one process measured at one thread count.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ThreadRun {
    pub framework: String,
    pub version: String,
    /// Thread count asked for.
    pub threads: usize,
    /// Thread count the framework reports using.
    pub reported_threads: usize,
    /// candle's convolution kernels (absent for torch).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kernels: Option<crate::ops::Kernels>,
    pub cells: Vec<CellResult>,
    pub latency: Option<LatencyResult>,
    /// Batch-1 latency of the health step (`health-infer`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub health_latency: Option<LatencyResult>,
    /// The policy server's round trips (absent for torch).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub serve: Vec<ServeLatency>,
    /// The machine's measured FMA peak at this thread count (absent for
    /// torch, and on a CPU without FMA).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub peak: Option<super::roofline::Peak>,
}

/// The machine the numbers come from.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Machine {
    pub cpu: String,
    pub logical_cpus: usize,
}

impl Machine {
    pub fn this() -> Self {
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|s| {
                s.lines()
                    .find(|l| l.starts_with("model name"))
                    .and_then(|l| l.split(':').nth(1))
                    .map(|m| m.trim().to_string())
            })
            .unwrap_or_else(|| "unknown".into());
        let logical_cpus = std::thread::available_parallelism().map_or(0, |n| n.get());
        Self { cpu, logical_cpus }
    }
}

/// A whole candle run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BenchReport {
    pub options: BenchOptions,
    pub machine: Machine,
    pub runs: Vec<ThreadRun>,
}

impl BenchReport {
    pub fn new(options: BenchOptions, runs: Vec<ThreadRun>) -> Self {
        Self {
            options,
            machine: Machine::this(),
            runs,
        }
    }

    pub fn write_json(&self, path: &Path) -> Result<()> {
        crate::train::epoch::write_json(path, self)
    }

    /// The aligned table: one row per training cell, then the latency rows.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "machine: {} ({} logical CPUs)",
            self.machine.cpu, self.machine.logical_cpus
        );
        for run in &self.runs {
            if let Some(p) = &run.peak {
                let _ = writeln!(
                    s,
                    "FP32 FMA peak ({}-lane, measured): {:.1} GFLOP/s on 1 thread, {:.1} on {}",
                    p.lanes, p.one_thread_gflops, p.all_threads_gflops, p.threads
                );
            }
        }
        let _ = writeln!(
            s,
            "{:<8} {:>8} {:>6} {:>8} {:>12} {:>12} {:>10} {:>9} {:>8}",
            "stage",
            "kernels",
            "batch",
            "threads",
            "samples/s",
            "step ms",
            "steps",
            "GFLOP/s",
            "of peak"
        );
        for stage in Stage::TRAIN {
            for run in &self.runs {
                for c in run.cells.iter().filter(|c| c.stage == stage) {
                    let (gflops, of_peak) = roofline_columns(c, run.peak.as_ref());
                    let _ = writeln!(
                        s,
                        "{:<8} {:>8} {:>6} {:>8} {:>12.1} {:>12.2} {:>10} {:>9} {:>8}",
                        stage.name(),
                        kernels_name(run),
                        c.batch,
                        c.threads,
                        c.samples_per_s,
                        c.step_ms_median,
                        c.steps,
                        gflops,
                        of_peak
                    );
                }
            }
        }
        type Pick = fn(&ThreadRun) -> Option<&LatencyResult>;
        let latencies: [(&str, Pick); 2] = [
            ("fusion-infer", |r| r.latency.as_ref()),
            ("health-infer", |r| r.health_latency.as_ref()),
        ];
        for (name, get) in latencies {
            let lat: Vec<_> = self
                .runs
                .iter()
                .filter_map(|r| get(r).map(|l| (kernels_name(r), l)))
                .collect();
            if lat.is_empty() {
                continue;
            }
            let _ = writeln!(s);
            let _ = writeln!(
                s,
                "{:<14} {:>8} {:>8} {:>12} {:>12} {:>8}",
                name, "kernels", "threads", "median ms", "p90 ms", "runs"
            );
            for (k, l) in lat {
                let _ = writeln!(
                    s,
                    "{:<14} {:>8} {:>8} {:>12.3} {:>12.3} {:>8}",
                    "batch 1", k, l.threads, l.median_ms, l.p90_ms, l.runs
                );
            }
        }
        let serve: Vec<_> = self
            .runs
            .iter()
            .flat_map(|r| r.serve.iter().map(move |l| (kernels_name(r), l)))
            .collect();
        if !serve.is_empty() {
            let _ = writeln!(s);
            let _ = writeln!(
                s,
                "{:<14} {:>8} {:>8} {:>12} {:>12} {:>10} {:>8}",
                "serve", "kernels", "threads", "median ms", "p90 ms", "server ms", "runs"
            );
            for (k, l) in serve {
                let _ = writeln!(
                    s,
                    "{:<14} {:>8} {:>8} {:>12.3} {:>12.3} {:>10.3} {:>8}",
                    format!("{} batch 1", l.transport),
                    k,
                    l.latency.threads,
                    l.latency.median_ms,
                    l.latency.p90_ms,
                    l.server_ms_median,
                    l.latency.runs
                );
            }
        }
        s
    }
}

/// A training cell's achieved GFLOP/s (its counted FLOPs over the median
/// step) and that as a share of the run's measured peak; `-` where either
/// is unknown.
fn roofline_columns(c: &CellResult, peak: Option<&super::roofline::Peak>) -> (String, String) {
    let Some(flops) = c.flops_per_step else {
        return ("-".into(), "-".into());
    };
    let gflops = flops / (c.step_ms_median * 1e-3) / 1e9;
    let of_peak = peak.map_or("-".into(), |p| {
        format!("{:.1}%", 100.0 * gflops / p.all_threads_gflops)
    });
    (format!("{gflops:.1}"), of_peak)
}

fn kernels_name(run: &ThreadRun) -> &'static str {
    match run.kernels {
        Some(crate::ops::Kernels::Fused) => "fused",
        Some(crate::ops::Kernels::Candle) => "candle",
        None => "-",
    }
}
