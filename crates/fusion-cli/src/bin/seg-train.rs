//! `seg-train --config <toml> [--resume]`: Stage 1: train the segmentation encoder-decoder on RGB + remapped labels.
//! The logic lives in `fusion_core::stages::seg`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use fusion_core::stages::{seg, RunOptions};

#[derive(Parser)]
#[command(
    version,
    about = "Stage 1: train the segmentation encoder-decoder on RGB + remapped labels."
)]
struct Args {
    /// Stage config (TOML), e.g. configs/quick/seg.toml.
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
        if args.reuse && seg::up_to_date(&args.config)? {
            println!("{}: up to date", args.config.display());
            return Ok(());
        }
        seg::run(&args.config, &opts)?;
        Ok(())
    })())
}
