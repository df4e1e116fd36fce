//! `evaluate --config <toml>`: Stage 4: the paper's Huber table, segmentation
//! quality, multiplier traces, closed-loop driving and ablations, as
//! `report.md` / `report.json` / `predictions.csv` / PNG figures.
//! The logic lives in `fusion_core::stages::evaluate`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use fusion_core::stages::evaluate;

/// Stage 4: evaluate trained heads on the test sets (report, figures, closed loop).
#[derive(Parser)]
#[command(version)]
struct Args {
    /// Stage config (TOML), e.g. configs/quick/eval.toml.
    #[arg(long)]
    config: PathBuf,
}

fn run(args: Args) -> anyhow::Result<()> {
    let out = evaluate::run(&args.config, &fusion_core::reporter::Reporter::terminal())?;
    let r = &out.report;
    println!("Huber loss x 1e-3, model {}:", r.huber.model);
    for c in &r.huber.cells {
        let paper = c.paper_e3.map_or("-".into(), |p| format!("{p:.1}"));
        println!(
            "  {:<14} {:<11} {:>8.2}  (paper {paper}){}",
            c.weather,
            c.sensors,
            c.huber_e3,
            if c.best { "  best" } else { "" }
        );
    }
    for q in &r.segmentation {
        println!(
            "segmentation {:<14} mIoU {:.3}  pixel accuracy {:.3}",
            q.weather, q.miou, q.pixel_accuracy
        );
    }
    for c in &r.closed_loop {
        println!(
            "closed loop video {}: {:<14} {:<14} {:<11} {}/{} turns clean, {}/{} through, {} lane departures, {} curb contacts",
            c.video, c.model, c.weather, c.sensors, c.summary.successes, c.summary.drives, c.summary.completions, c.summary.drives, c.summary.lane_departures, c.summary.curb_contacts
        );
    }
    let t = &out.timing;
    for phase in &t.phases {
        println!("timings: {}", phase.describe());
    }
    println!(
        "evaluated {} samples in {:.1} s ({:.0} samples/s); closed loop {} steps in {:.1} s ({:.0} steps/s)",
        t.samples,
        t.open_loop_s,
        t.samples as f64 / t.open_loop_s.max(1e-9),
        t.closed_loop_steps,
        t.closed_loop_s,
        t.closed_loop_steps as f64 / t.closed_loop_s.max(1e-9)
    );
    println!("wrote {}/report.md", out.run_dir.display());
    Ok(())
}

fn main() -> ExitCode {
    fusion_core::runtime::configure();
    let args = Args::parse();
    fusion_cli::finish(fusion_core::runtime::run_on_pool(|| run(args)))
}
