//! `depth-train --config <toml> [--resume]`: Stage 2: train the depth control net (depth -> steering) from scratch.
//! The logic lives in `fusion_core::stages::depth`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use fusion_core::stages::{depth, RunOptions};

#[derive(Parser)]
#[command(
    version,
    about = "Stage 2: train the depth control net (depth -> steering) from scratch."
)]
struct Args {
    /// Stage config (TOML), e.g. configs/quick/depth.toml.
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
}

fn main() -> ExitCode {
    let args = Args::parse();
    let opts = RunOptions {
        resume: args.resume,
        stop_after: args.stop_after,
        ..RunOptions::default()
    };
    fusion_cli::finish((|| {
        if args.reuse && depth::up_to_date(&args.config)? {
            println!("{}: up to date", args.config.display());
            return Ok(());
        }
        depth::run(&args.config, &opts)?;
        Ok(())
    })())
}
