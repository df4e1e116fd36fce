//! `depth-train --config <toml> [--resume | --reuse]`: Stage 2: train the depth control net (depth -> steering) from scratch.
//! The logic lives in `fusion_core::stages::depth`.

use std::process::ExitCode;

use clap::Parser;
use fusion_cli::TrainArgs;
use fusion_core::stages::{depth, RunOptions};

#[derive(Parser)]
#[command(
    version,
    about = "Stage 2: train the depth control net (depth -> steering) from scratch."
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
        |config, _| depth::up_to_date(config),
        |config, opts| depth::run(config, opts).map(|_| ()),
    )
}
