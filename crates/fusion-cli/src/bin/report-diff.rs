//! `report-diff EXPECTED ACTUAL`: compare two evaluation `report.json`
//! files (CI's regression check); exits non-zero and lists every difference
//! when they disagree beyond the tolerances of `fusion_core::eval::regression`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use fusion_core::eval::regression;

/// Compare a fresh report.json with the expected one.
#[derive(Parser)]
#[command(version)]
struct Args {
    /// The committed report, e.g. fixtures/expected/ci-report.json.
    expected: PathBuf,
    /// The fresh report, e.g. runs/ci/eval/report.json.
    actual: PathBuf,
}

fn read(path: &PathBuf) -> anyhow::Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))
}

fn run(args: Args) -> anyhow::Result<()> {
    let differences = regression::diff(&read(&args.expected)?, &read(&args.actual)?);
    if differences.is_empty() {
        println!(
            "{} matches {}",
            args.actual.display(),
            args.expected.display()
        );
        return Ok(());
    }
    for d in &differences {
        println!("{d}");
    }
    anyhow::bail!(
        "{}: {} differences from {} (regenerate it with scripts/ci-regression.sh --update if the change is intended)",
        args.actual.display(),
        differences.len(),
        args.expected.display()
    )
}

fn main() -> ExitCode {
    fusion_cli::finish(run(Args::parse()))
}
