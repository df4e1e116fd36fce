//! Training and inference speed of the candle models, measured the same way as
//! the PyTorch reference in `scripts/bench/torch_bench.py` (docs/performance.md).
//!
//! What is measured, per (stage, batch, thread count), on seeded synthetic data:
//!
//! - `depth`: `[B, 1, 128, 128]` -> steer `[B, 1]`, Huber, backward, AdamW step.
//! - `seg`: `[B, 3, 128, 128]` -> logits `[B, 8, 128, 128]`, per-pixel
//!   cross-entropy, backward, AdamW step.
//! - `fusion`: conditional head on cached `[B, 5]` + `[B, 64]` features, Huber,
//!   backward, AdamW step.
//! - `serve`: batch-1 round trip of one 128x128 frame through the policy
//!   server (`serve`), over loopback TCP and a Unix socket (candle only).
//! - `fusion-infer`: batch-1 latency of the full fusion step (seg encoder + depth
//!   perception + head), median and p90.
//! - `health-infer`: the same for the shipped gated health head
//!   (`configs/*/fusion-health-gate.toml`) with its health signals: seg
//!   encoder and decoder (the entropy), depth perception and the depth
//!   fractions, then the head (Mahalanobis distances, gate, depth-net
//!   fallback, certainty), as `eval::policy::steer_frame` computes a frame.
//!
//! Timing ([`timing::measure`]): warm-up for at least one step and `warmup`
//! seconds, then timed steps until `seconds` have passed (and at least
//! `min_steps`); samples/s = batch x steps / wall time of the timed loop.
//!
//! Thread counts: candle 0.11.1 sizes its CPU pools once per process from
//! `CANDLE_NUM_THREADS` / `RAYON_NUM_THREADS` (`candle_core::utils::get_num_threads`
//! reads the latter; the pools are `OnceLock`s), and so does rayon's global pool
//! that our max-pool uses. So [`run`] re-executes the current binary once per
//! thread count with those variables set and [`WORKER_ENV`] holding the options
//! as JSON; the worker measures and writes its JSON to a file named in them.

pub mod epoch;
pub mod export;
pub mod report;
pub mod roofline;
pub mod serve;
pub mod timing;
pub mod workloads;

use std::path::{Path, PathBuf};
use std::process::Command;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::ops::Kernels;
use crate::reporter::Reporter;
use crate::train::epoch::write_json;

pub use report::{BenchReport, CellResult, LatencyResult, Machine, Stage, ThreadRun};
pub use timing::{measure, Timing};

/// Environment variable that marks a worker process; holds [`WorkerSpec`] as JSON.
pub const WORKER_ENV: &str = "FUSION_BENCH_WORKER";

/// Options of one benchmark run (the CLI's flags).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchOptions {
    /// Training batch sizes.
    pub batches: Vec<usize>,
    /// Thread counts; one worker process each.
    pub threads: Vec<usize>,
    /// Timed seconds per measurement.
    pub seconds: f64,
    /// Warm-up seconds per measurement (at least one step is always run).
    pub warmup: f64,
    /// Least number of timed steps per training measurement.
    pub min_steps: usize,
    /// Least number of timed runs of the latency measurement.
    pub latency_runs: usize,
    /// Which measurements.
    pub stages: Vec<Stage>,
    /// Seed of the weights and the synthetic data.
    pub seed: u64,
    /// Convolution kernels to measure, one worker process each.
    #[serde(default = "default_kernels")]
    pub kernels: Vec<Kernels>,
}

fn default_kernels() -> Vec<Kernels> {
    vec![Kernels::Fused, Kernels::Candle]
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self {
            batches: vec![8, 32, 128],
            threads: vec![1, 2],
            seconds: 3.0,
            warmup: 1.0,
            min_steps: 2,
            latency_runs: 50,
            stages: Stage::ALL.to_vec(),
            seed: 0,
            kernels: default_kernels(),
        }
    }
}

impl BenchOptions {
    pub fn validate(&self) -> Result<()> {
        let bad = |flag, msg| Err(Error::flag(flag, msg));
        if self.batches.is_empty() || self.batches.contains(&0) {
            return bad("batch", "give one or more positive batch sizes");
        }
        if self.threads.is_empty() || self.threads.contains(&0) {
            return bad("threads", "give one or more positive thread counts");
        }
        if !(self.seconds.is_finite() && self.seconds > 0.0) {
            return bad("seconds", "must be a positive number");
        }
        if !(self.warmup.is_finite() && self.warmup >= 0.0) {
            return bad("warmup", "must be a non-negative number");
        }
        if self.kernels.is_empty() {
            return bad("kernels", "give fused, candle or both");
        }
        if self.min_steps == 0 || self.latency_runs == 0 {
            return bad("min-steps", "min-steps and latency-runs must be positive");
        }
        Ok(())
    }
}

/// What a worker process is told through [`WORKER_ENV`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkerSpec {
    pub options: BenchOptions,
    pub threads: usize,
    /// The convolution kernels this worker measures.
    #[serde(default)]
    pub kernels: Kernels,
    /// Where the worker writes its [`ThreadRun`] as JSON.
    pub out: PathBuf,
}

/// The worker spec from the environment, if this process is a worker.
pub fn worker_spec_from_env() -> Result<Option<WorkerSpec>> {
    match std::env::var(WORKER_ENV) {
        Err(_) => Ok(None),
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| syntax(Path::new(&format!("${WORKER_ENV}")), &e)),
    }
}

/// Measures everything in this process for `spec.threads` and writes the JSON.
pub fn run_worker(spec: &WorkerSpec, reporter: &Reporter) -> Result<()> {
    let got = candle_core::utils::get_num_threads();
    if got != spec.threads {
        return Err(Error::Worker {
            threads: spec.threads,
            msg: format!("candle sees {got} threads (RAYON_NUM_THREADS not applied)"),
        });
    }
    // On a pool thread, as the stage binaries run (runtime::run_on_pool).
    let run = crate::runtime::run_on_pool(|| -> Result<ThreadRun> {
        let mut run = workloads::run_all(&spec.options, spec.threads, spec.kernels, reporter)?;
        if spec.options.stages.contains(&Stage::Serve) {
            run.serve = serve::round_trips(&spec.options, spec.threads, spec.kernels, reporter)?;
        }
        Ok(run)
    })?;
    write_json(&spec.out, &run)
}

/// Runs one worker process per thread count and gathers their results.
pub fn run(options: &BenchOptions, reporter: &Reporter) -> Result<BenchReport> {
    options.validate()?;
    let exe = std::env::current_exe().map_err(|e| Error::io(Path::new("current_exe"), e))?;
    let dir = tempfile_dir()?;
    let mut runs = Vec::new();
    let cells = options
        .threads
        .iter()
        .flat_map(|&t| options.kernels.iter().map(move |&k| (t, k)));
    for (threads, kernels) in cells {
        let out = dir.join(format!("threads-{threads}-{kernels:?}.json"));
        let spec = WorkerSpec {
            options: options.clone(),
            threads,
            kernels,
            out: out.clone(),
        };
        let spec_json = serde_json::to_string(&spec)
            .map_err(|e| Error::mismatch(format!("worker spec to JSON: {e}")))?;
        reporter.status(format!(
            "bench: candle worker, {threads} thread(s), {kernels:?} kernels"
        ));
        let status = Command::new(&exe)
            .env(WORKER_ENV, spec_json)
            .env("RAYON_NUM_THREADS", threads.to_string())
            .env("CANDLE_NUM_THREADS", threads.to_string())
            .status()
            .map_err(|e| Error::io(&exe, e))?;
        if !status.success() {
            return Err(Error::Worker {
                threads,
                msg: format!("exited with {status}"),
            });
        }
        let text = std::fs::read_to_string(&out).map_err(|e| Error::io(&out, e))?;
        let run: ThreadRun = serde_json::from_str(&text).map_err(|e| syntax(&out, &e))?;
        runs.push(run);
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(BenchReport::new(options.clone(), runs))
}

/// A JSON file (or variable) `path` that does not parse.
fn syntax(path: &Path, e: &serde_json::Error) -> Error {
    Error::Syntax {
        path: path.to_path_buf(),
        line: Some(e.line()),
        msg: crate::error::one_line(&e.to_string()),
    }
}

/// A fresh private folder under the system temp dir for the workers' files.
fn tempfile_dir() -> Result<PathBuf> {
    let base = std::env::temp_dir();
    for i in 0..1000u32 {
        let dir = base.join(format!("fusion-bench-{}-{i}", std::process::id()));
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(Error::io(&dir, e)),
        }
    }
    Err(Error::io(
        &base,
        std::io::Error::other("could not create a temp folder"),
    ))
}

/// Parses `"8,32,128"`.
pub fn parse_list(flag: &str, text: &str) -> Result<Vec<usize>> {
    text.split(',')
        .map(|s| {
            s.trim()
                .parse::<usize>()
                .map_err(|e| Error::flag(flag, format!("`{s}`: {e}")))
        })
        .collect()
}

/// Parses `"depth,seg"` (the `--stages` flag).
pub fn parse_stages(text: &str) -> Result<Vec<Stage>> {
    text.split(',')
        .map(|s| {
            Stage::parse(s.trim())
                .ok_or_else(|| Error::flag("stages", format!("unknown stage `{s}`")))
        })
        .collect()
}

/// Parses `"fused,candle"` (the `--kernels` flag).
pub fn parse_kernels(text: &str) -> Result<Vec<Kernels>> {
    text.split(',')
        .map(|s| match s.trim() {
            "fused" => Ok(Kernels::Fused),
            "candle" => Ok(Kernels::Candle),
            other => Err(Error::flag(
                "kernels",
                format!("unknown `{other}` (fused, candle)"),
            )),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_validate_and_lists_parse() {
        assert!(BenchOptions::default().validate().is_ok());
        let bad = BenchOptions {
            batches: vec![0],
            ..Default::default()
        };
        assert!(bad.validate().is_err());
        assert_eq!(parse_list("batch", "8, 32,128").unwrap(), vec![8, 32, 128]);
        assert!(parse_list("batch", "8,x").is_err());
        assert_eq!(
            parse_stages("seg, depth").unwrap(),
            vec![Stage::Seg, Stage::Depth]
        );
        assert_eq!(
            parse_kernels("candle, fused").unwrap(),
            vec![Kernels::Candle, Kernels::Fused]
        );
        let err = parse_stages("seg,warp").unwrap_err().to_string();
        assert_eq!(err, "invalid option `--stages`: unknown stage `warp`");
        assert!(parse_kernels("cuda").is_err());
        let spec = WorkerSpec {
            options: BenchOptions::default(),
            threads: 2,
            kernels: Kernels::Candle,
            out: "x.json".into(),
        };
        let back: WorkerSpec =
            serde_json::from_str(&serde_json::to_string(&spec).unwrap()).unwrap();
        assert_eq!(back.options, spec.options);
        assert_eq!(back.kernels, Kernels::Candle);
    }
}
