//! The run folder of a training stage (config key `run_dir`):
//!
//! ```text
//! <run_dir>/config.json              resolved config, written before training starts
//! <run_dir>/checkpoint.safetensors   after every epoch (train::epoch)
//! <run_dir>/best.safetensors         best validation epoch so far
//! <run_dir>/metrics.json             per-epoch curves; the stage's summary at the end
//! <run_dir>/<stage>.safetensors      the stage's output (best weights), written last
//! ```
//!
//! Nothing is created before every input has been read and checked, so a
//! refused run leaves no folder behind. Every file is written atomically.
//!
//! Every state a kill, a full disk or an error leaves is continued by
//! `--resume`: from the last checkpoint, or afresh where there is none yet
//! (killed before the first epoch ended, `--stop-after 0`); the temporary
//! files of interrupted writes (`*.<pid>.<n>.tmp`) are removed first. A run
//! whose training diverged is moved aside (`train::epoch`), so that the
//! corrected config starts in the same folder.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::Device;
use candle_nn::VarMap;
use serde::Serialize;
use serde_json::{json, Map, Value};

use super::preamble::resolved_config;
use crate::data::Split;
use crate::error::{Error, Result};
use crate::features::frozen::{CONFIG_KEY, STAGE_KEY};
use crate::reporter::Reporter;
use crate::train::checkpoint::{load_checkpoint, load_weights_strict, save_weights, Checkpoint};
use crate::train::epoch::{
    write_json, LoopOutcome, Task, Validation, CHECKPOINT_FILE, CONFIG_FILE, METRICS_FILE,
};

/// Options of a run besides its config (command-line flags).
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Continue from `<run_dir>/checkpoint.safetensors`.
    pub resume: bool,
    /// Exit after this many completed epochs, as if killed (for testing resume).
    pub stop_after: Option<u64>,
    /// fusion-train: train with this seed instead of the config's, into
    /// `<run_dir>/seed-<N>` (the ablation trains every head with several seeds).
    pub seed: Option<u64>,
    /// Where the run's lines and progress bars go (the terminal by default).
    pub reporter: Reporter,
}

/// For pipelines (`--reuse`): whether `run_dir` already holds a finished
/// `output` trained from exactly `cfg` (its [`resolved_config`]). `Ok(false)`
/// when the folder is absent or empty; an error when it holds something else
/// (another config, or an unfinished run), which only the user may remove.
pub fn is_current(run_dir: &Path, output: &str, cfg: &impl Serialize) -> Result<bool> {
    let resolved = &resolved_config(cfg)?;
    let non_empty = std::fs::read_dir(run_dir)
        .map(|mut d| d.next().is_some())
        .unwrap_or(false);
    if !non_empty {
        return Ok(false);
    }
    let config_json = run_dir.join(CONFIG_FILE);
    let recorded: Option<serde_json::Value> = std::fs::read_to_string(&config_json)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    if recorded.as_ref() != Some(resolved) {
        return Err(Error::invalid(
            run_dir,
            format!("holds a run of another config (see its {CONFIG_FILE}); remove it or rerun with scripts/pipeline.sh --force"),
        ));
    }
    if !run_dir.join(output).is_file() {
        return Err(Error::invalid(
            run_dir,
            format!("holds an unfinished run of this config (no {output}); continue it with --resume or remove it"),
        ));
    }
    Ok(true)
}

/// A prepared run folder.
pub struct RunDir {
    pub path: PathBuf,
    /// The checkpoint to continue from, with `--resume`.
    pub resume: Option<Checkpoint>,
    /// Metadata of every weight file of this run: stage and resolved config.
    pub metadata: HashMap<String, String>,
    /// The stage training in it (`seg`, `depth`, `fusion`).
    pub stage: String,
    /// The options the run was started with.
    pub opts: RunOptions,
    /// The stage's TOML (named by errors about its fields).
    pub config_path: PathBuf,
}

/// The cheap part of [`prepare`], run before any slow input is read: refuses
/// a non-empty run folder without `--resume` (pointing to `--resume` where it
/// holds a run that was started).
pub fn precheck(run_dir: &Path, opts: &RunOptions) -> Result<()> {
    if opts.resume {
        return Ok(());
    }
    let non_empty = std::fs::read_dir(run_dir)
        .map(|mut d| d.next().is_some())
        .unwrap_or(false);
    if run_dir.join(CONFIG_FILE).is_file() && !run_dir.join(CHECKPOINT_FILE).exists() {
        return Err(Error::invalid(
            run_dir,
            format!("holds a run stopped before its first checkpoint (its {CONFIG_FILE}); continue it with --resume, or remove it"),
        ));
    }
    if non_empty || run_dir.is_file() {
        return Err(Error::AlreadyExists {
            path: run_dir.to_path_buf(),
        });
    }
    Ok(())
}

/// Removes the temporary files of atomic writes that a kill interrupted
/// (`<name>.<pid>.<n>.tmp`, data::io); returns how many.
pub fn remove_orphan_temp_files(run_dir: &Path) -> Result<usize> {
    let Ok(entries) = std::fs::read_dir(run_dir) else {
        return Ok(0);
    };
    let mut n = 0;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let parts: Vec<&str> = name.rsplitn(4, '.').collect();
        let ours = parts.len() == 4
            && parts[0] == "tmp"
            && parts[1].bytes().all(|b| b.is_ascii_digit())
            && parts[2].bytes().all(|b| b.is_ascii_digit());
        if ours && e.file_type().is_ok_and(|t| t.is_file()) {
            std::fs::remove_file(e.path()).map_err(|err| Error::io(e.path(), err))?;
            n += 1;
        }
    }
    Ok(n)
}

/// The files a training run writes in its folder (module docs), which a
/// fresh start replaces.
const RUN_FILES: [&str; 3] = [
    crate::train::epoch::BEST_FILE,
    crate::train::epoch::METRICS_FILE,
    CHECKPOINT_FILE,
];

/// Creates (or, with `--resume`, reopens) the run folder of `stage` trained
/// from `cfg`; `config_path` names the TOML in errors.
pub fn prepare(
    run_dir: &Path,
    stage: &str,
    cfg: &impl Serialize,
    config_path: &Path,
    opts: &RunOptions,
) -> Result<RunDir> {
    let resolved = &resolved_config(cfg)?;
    let config_json = run_dir.join(CONFIG_FILE);
    let ck = run_dir.join(CHECKPOINT_FILE);
    precheck(run_dir, opts)?;
    let orphans = remove_orphan_temp_files(run_dir)?;
    if orphans > 0 {
        opts.reporter.line(format!(
            "{stage:<6} removed {orphans} temporary file(s) of interrupted writes in {}",
            run_dir.display()
        ));
    }
    if opts.resume && !ck.is_file() {
        // Killed (or stopped) before its first checkpoint: nothing to
        // continue, so the run starts afresh, in its own folder only.
        if let Ok(text) = std::fs::read_to_string(&config_json) {
            let started: Option<serde_json::Value> = serde_json::from_str(&text).ok();
            if started.as_ref() != Some(resolved) {
                return Err(Error::invalid(
                    config_path,
                    format!(
                        "differs from {}, the config the run in this folder started with; remove the folder to start another",
                        config_json.display()
                    ),
                ));
            }
        } else if std::fs::read_dir(run_dir).is_ok_and(|mut d| d.next().is_some()) {
            return Err(Error::invalid(
                &ck,
                "missing, and the folder holds files of no run of this config: nothing to resume",
            ));
        }
        for f in RUN_FILES {
            let p = run_dir.join(f);
            if p.is_file() {
                std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
            }
        }
        opts.reporter.line(format!(
            "{stage:<6} no checkpoint in {}: starting afresh",
            run_dir.display()
        ));
        std::fs::create_dir_all(run_dir).map_err(|e| Error::io(run_dir, e))?;
        write_json(&config_json, resolved)?;
        return Ok(finish_prepare(
            run_dir,
            stage,
            resolved,
            config_path,
            opts,
            None,
        ));
    }
    let resume = if opts.resume {
        let started: serde_json::Value = std::fs::read_to_string(&config_json)
            .map_err(|e| Error::io(&config_json, e))
            .and_then(|t| {
                serde_json::from_str(&t)
                    .map_err(|e| Error::invalid(&config_json, format!("not JSON: {e}")))
            })?;
        if &started != resolved {
            return Err(Error::invalid(
                config_path,
                format!(
                    "differs from {}, the config the run started with; a run resumes with its own config",
                    config_json.display()
                ),
            ));
        }
        Some(load_checkpoint(&ck, &Device::Cpu)?)
    } else {
        std::fs::create_dir_all(run_dir).map_err(|e| Error::io(run_dir, e))?;
        write_json(&config_json, resolved)?;
        None
    };
    Ok(finish_prepare(
        run_dir,
        stage,
        resolved,
        config_path,
        opts,
        resume,
    ))
}

fn finish_prepare(
    run_dir: &Path,
    stage: &str,
    resolved: &serde_json::Value,
    config_path: &Path,
    opts: &RunOptions,
    resume: Option<Checkpoint>,
) -> RunDir {
    let metadata = HashMap::from([
        (STAGE_KEY.to_string(), stage.to_string()),
        (CONFIG_KEY.to_string(), resolved.to_string()),
    ]);
    RunDir {
        path: run_dir.to_path_buf(),
        resume,
        metadata,
        stage: stage.to_string(),
        opts: opts.clone(),
        config_path: config_path.to_path_buf(),
    }
}

impl RunDir {
    /// The shared epoch loop's description of a run in this folder.
    pub fn loop_spec<'a>(
        &'a self,
        stage: &'a str,
        cfg: &'a crate::train::epoch::LoopConfig,
        varmap: &'a VarMap,
        opt: &'a mut crate::train::adamw::AdamW,
        n_train: usize,
        opts: &RunOptions,
    ) -> crate::train::epoch::LoopSpec<'a> {
        crate::train::epoch::LoopSpec {
            stage,
            cfg,
            run_dir: &self.path,
            config_path: &self.config_path,
            varmap,
            opt,
            n_train,
            resume: self.resume.clone(),
            stop_after: opts.stop_after,
            weights_metadata: self.metadata.clone(),
            reporter: opts.reporter.clone(),
        }
    }

    /// Trains `task` on the training samples of `split` in this folder
    /// through the shared loop (the trained variables and their optimiser),
    /// then loads the best epoch's weights into `varmap` and validates them
    /// again for the stage's report. `None` when `--stop-after` ended the run.
    pub fn train(
        &self,
        task: &mut dyn Task,
        cfg: &crate::train::epoch::LoopConfig,
        (varmap, opt): (&VarMap, &mut crate::train::adamw::AdamW),
        split: &Split,
    ) -> Result<Option<(LoopOutcome, Validation)>> {
        let n_train = split.train.len();
        let spec = self.loop_spec(&self.stage, cfg, varmap, opt, n_train, &self.opts);
        let outcome = crate::train::epoch::run(spec, task)?;
        if outcome.interrupted {
            return Ok(None);
        }
        load_weights_strict(&outcome.best_path, varmap)?;
        let val = task.validate()?;
        Ok(Some((outcome, val)))
    }

    /// Loads the best weights into `varmap` and writes them as `file_name`
    /// with this run's metadata plus `extra`. Returns the written path.
    pub fn write_output(
        &self,
        best: &Path,
        varmap: &VarMap,
        file_name: &str,
        extra: &[(&str, String)],
    ) -> Result<PathBuf> {
        self.write_output_fitted(best, varmap, file_name, extra, || Ok(()))
    }

    /// [`Self::write_output`], calling `fit` between loading the best
    /// checkpoint into `varmap` and writing it: for constants fitted on the
    /// best weights (a fusion head's path blend).
    pub fn write_output_fitted(
        &self,
        best: &Path,
        varmap: &VarMap,
        file_name: &str,
        extra: &[(&str, String)],
        fit: impl FnOnce() -> Result<()>,
    ) -> Result<PathBuf> {
        load_weights_strict(best, varmap)?;
        fit()?;
        let mut md = self.metadata.clone();
        for (k, v) in extra {
            md.insert((*k).to_string(), v.clone());
        }
        let out = self.path.join(file_name);
        save_weights(&out, varmap, md)?;
        Ok(out)
    }

    /// Writes the stage's summary to `metrics.json` (over the loop's
    /// per-epoch curves): the output file `weights`, the split's sizes, the
    /// best epoch, its validation and the history, plus the stage's `extra`
    /// fields.
    pub fn write_summary(
        &self,
        weights: &Path,
        split: &Split,
        (outcome, val): (&LoopOutcome, &Validation),
        extra: &[(&str, Value)],
    ) -> Result<()> {
        let mut summary: Map<String, Value> = extra
            .iter()
            .map(|(k, v)| ((*k).to_string(), v.clone()))
            .collect();
        if let Value::Object(common) = json!({
            "stage": self.stage,
            "status": "done",
            "weights": weights,
            "train_samples": split.train.len(),
            "val_samples": split.val.len(),
            "val_episodes": split.val_episodes,
            "best_epoch": outcome.history.best_epoch,
            "stopped_early": outcome.history.stopped_early,
            "val": { "loss": val.loss, "metrics": val.metrics },
            "history": outcome.history,
        }) {
            summary.extend(common);
        }
        write_json(&self.path.join(METRICS_FILE), &summary)
    }
}
