//! Stage 4: evaluate the trained heads the way the paper does, then further.
//!
//! Writes into `run_dir` (built in `<run_dir>.partial` and renamed when
//! complete, so a refused or failed run leaves no report behind):
//!
//! ```text
//! report.json  report.md         the numbers, one structure, two renderings
//! predictions.csv                every (model, seed, sample, sensor configuration) prediction
//! multipliers.csv multipliers.png  M_D and M_E per frame through a left turn
//! reconstruction.png             RGB / ground truth / decoder output per weather
//! trajectories-<video>.png       closed-loop drives seen from above
//! ```
//!
//! This module is the orchestration: loading and checking is
//! `eval::artifacts`, the report `eval::assemble`, the figures `eval::figures`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::config::eval::EvalConfig;
use crate::data::LabelRemap;
use crate::error::{Error, Result};
use crate::eval::artifacts::{load_heads, load_test_sets, open_test_sets};
use crate::eval::assemble::{write_report, Evaluation, CLOSED_LOOP_PHASE};
use crate::eval::report::Report;
use crate::reporter::Reporter;
use crate::runtime::{Phase, Phases};

/// Seconds spent and throughput, printed (not part of the deterministic report).
#[derive(Debug, Clone)]
pub struct Timing {
    pub samples: usize,
    pub open_loop_s: f64,
    pub closed_loop_steps: u64,
    pub closed_loop_s: f64,
    /// Wall and CPU seconds of each phase, in the order they ran.
    pub phases: Vec<Phase>,
}

pub struct Outcome {
    pub report: Report,
    pub run_dir: PathBuf,
    pub timing: Timing,
}

/// Runs the evaluation of `config_path`.
pub fn run(config_path: &Path, reporter: &Reporter) -> Result<Outcome> {
    let cfg = EvalConfig::load(config_path)?;
    // Refuse an existing report before any slow work.
    let non_empty = std::fs::read_dir(&cfg.run_dir)
        .map(|mut d| d.next().is_some())
        .unwrap_or(false);
    if non_empty || cfg.run_dir.is_file() {
        return Err(Error::AlreadyExists {
            path: cfg.run_dir.clone(),
        });
    }
    let mut phases = Phases::default();
    let remap = LabelRemap::load(&cfg.labels)?;
    let datasets = open_test_sets(&cfg)?;

    let (heads, producers) = phases.time("load heads", || load_heads(&cfg, config_path))?;
    // Decode each test set once (or read its decoded cache) and cache its features.
    let started = Instant::now();
    let sets = load_test_sets(&cfg, datasets, &remap, &producers, reporter, &mut phases)?;
    let samples: usize = sets.iter().map(|s| s.images.n).sum();

    let tmp = cfg.run_dir.with_file_name(format!(
        ".{}.partial",
        cfg.run_dir
            .file_name()
            .map_or("eval".into(), |n| n.to_string_lossy().into_owned())
    ));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let evaluation = Evaluation {
        cfg: &cfg,
        config_path,
        remap: &remap,
        producers: &producers,
        heads: &heads,
        sets: &sets,
    };
    let result = write_report(&evaluation, &tmp, reporter, &mut phases);
    let (report, closed_loop_steps) = match result {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    let closed_loop_s = phases.wall_s(CLOSED_LOOP_PHASE);
    let open_loop_s = started.elapsed().as_secs_f64() - closed_loop_s;
    if let Some(parent) = cfg.run_dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    }
    if cfg.run_dir.is_dir() {
        // An empty folder (checked above): replace it.
        std::fs::remove_dir(&cfg.run_dir).map_err(|e| Error::io(&cfg.run_dir, e))?;
    }
    std::fs::rename(&tmp, &cfg.run_dir).map_err(|e| Error::io(&cfg.run_dir, e))?;
    Ok(Outcome {
        report,
        run_dir: cfg.run_dir.clone(),
        timing: Timing {
            samples,
            open_loop_s,
            closed_loop_steps,
            closed_loop_s,
            phases: phases.phases,
        },
    })
}
