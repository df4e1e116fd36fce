//! `fusion-train --config <toml> [--resume]`: Stage 3: train a fusion head over the frozen seg encoder and depth perception.
//! The logic lives in `fusion_core::stages::fusion`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use fusion_core::stages::{fusion, RunOptions};

#[derive(Parser)]
#[command(
    version,
    about = "Stage 3: train a fusion head over the frozen seg encoder and depth perception."
)]
struct Args {
    /// Stage config (TOML), e.g. configs/quick/fusion-conditional.toml.
    #[arg(long)]
    config: PathBuf,
    /// Continue from <run_dir>/checkpoint.safetensors.
    #[arg(long, conflicts_with = "reuse")]
    resume: bool,
    /// Do nothing if the run folder already holds this stage's output from
    /// this same config (for pipelines); refuse one from another config.
    #[arg(long)]
    reuse: bool,
    /// Exit after this many completed epochs, as if killed (for testing --resume).
    #[arg(long, value_name = "EPOCHS")]
    stop_after: Option<u64>,
    /// Train with seed N instead of the config's [training] seed, into
    /// <run_dir>/seed-N (the ablation trains each head with several seeds).
    #[arg(long, value_name = "N")]
    seed: Option<u64>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let opts = RunOptions {
        resume: args.resume,
        stop_after: args.stop_after,
        seed: args.seed,
    };
    fusion_cli::finish((|| {
        if args.reuse && fusion::up_to_date(&args.config, &opts)? {
            println!("{}: up to date", args.config.display());
            return Ok(());
        }
        fusion::run(&args.config, &opts)?;
        Ok(())
    })())
}
