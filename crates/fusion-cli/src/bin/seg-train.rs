//! `seg-train --config <toml> [--resume | --reuse]`: Stage 1: train the segmentation encoder-decoder on RGB + remapped labels.
//! The logic lives in `fusion_core::stages::seg`.

use std::process::ExitCode;

use clap::Parser;
use fusion_cli::TrainArgs;
use fusion_core::stages::{seg, RunOptions};

#[derive(Parser)]
#[command(
    version,
    about = "Stage 1: train the segmentation encoder-decoder on RGB + remapped labels."
)]
struct Args {
    #[command(flatten)]
    train: TrainArgs,
}

fn main() -> ExitCode {
    fusion_core::runtime::configure();
    let args = Args::parse();
    fusion_cli::train_stage(
        &args.train,
        RunOptions::default(),
        |config, _| seg::up_to_date(config),
        |config, opts| seg::run(config, opts).map(|_| ()),
    )
}
