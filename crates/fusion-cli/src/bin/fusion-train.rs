//! `fusion-train --config <toml> [--seed N] [--resume | --reuse]`: Stage 3:
//! train a fusion head over the frozen seg encoder and depth perception.
//! `fusion-train --config <toml> --prepare [<toml>...]`: only build the
//! configs' shared feature banks, with every thread (the pipeline's step
//! before the heads fan out).
//! The logic lives in `fusion_core::stages::fusion`.

use std::process::ExitCode;

use clap::Parser;
use fusion_cli::TrainArgs;
use fusion_core::stages::{fusion, RunOptions};

#[derive(Parser)]
#[command(
    version,
    about = "Stage 3: train a fusion head over the frozen seg encoder and depth perception."
)]
struct Args {
    #[command(flatten)]
    train: TrainArgs,
    /// Train with seed N instead of the config's [training] seed, into
    /// <run_dir>/seed-N (the ablation trains each head with several seeds).
    #[arg(long, value_name = "N", allow_negative_numbers = true, value_parser = fusion_cli::parse_seed)]
    seed: Option<u64>,
    /// Train nothing: build the decoded cache and the stored feature bank of
    /// --config and of each further config given here, with every thread of
    /// RAYON_NUM_THREADS, so that heads trained in parallel afterwards read
    /// them instead of one building them while the others wait.
    #[arg(long, value_name = "CONFIG", num_args = 0.., conflicts_with_all = ["seed", "resume", "reuse", "stop_after"])]
    prepare: Option<Vec<std::path::PathBuf>>,
}

fn main() -> ExitCode {
    fusion_core::runtime::configure();
    let args = Args::parse();
    if let Some(more) = &args.prepare {
        let configs: Vec<_> = std::iter::once(args.train.config.clone())
            .chain(more.iter().cloned())
            .collect();
        let reporter = fusion_core::reporter::Reporter::default();
        return fusion_cli::finish(fusion_core::runtime::run_on_pool(|| {
            Ok(fusion::prepare_features(&configs, &reporter)?)
        }));
    }
    fusion_cli::train_stage(
        &args.train,
        RunOptions {
            seed: args.seed,
            ..RunOptions::default()
        },
        fusion::up_to_date,
        |config, opts| fusion::run(config, opts).map(|_| ()),
    )
}
