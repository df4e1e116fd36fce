//! `datagen`: record training and test datasets with the built-in simulator.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use fusion_core::config::datagen::DatagenConfig;
use fusion_core::stages::datagen;

/// Record CARLA-format datasets (RGB, depth, semantics, measurements) with
/// the built-in driving simulator.
#[derive(Parser)]
#[command(version)]
struct Args {
    /// Stage configuration (TOML), e.g. configs/quick/datagen.toml.
    #[arg(long, required_unless_present = "verify")]
    config: Option<PathBuf>,
    /// Check that the dataset folder DIR (recorded here or with CARLA) reads
    /// back whole: every measurement and every PNG; record nothing.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "preview", "bench"])]
    verify: Option<PathBuf>,
    /// Write here instead of the config's `output` folder.
    #[arg(long, value_name = "DIR")]
    output: Option<PathBuf>,
    /// Write a contact sheet PNG (RGB in ClearNoon and MidRainSunset, depth,
    /// semantics) of the configured scenes to this path, and record nothing.
    #[arg(long, value_name = "PNG", conflicts_with = "bench")]
    preview: Option<PathBuf>,
    /// Do nothing if the output folder exists and was made from this same
    /// config (for pipelines); still refuse one made from another config.
    #[arg(long)]
    reuse: bool,
    /// Print rendering and writing speed on the configured scenes, and record nothing.
    #[arg(long)]
    bench: bool,
    /// Print steering-label statistics of the configured training set for
    /// both experts (pure pursuit and the autopilot), and record nothing.
    #[arg(long, conflicts_with_all = ["bench", "preview"])]
    label_stats: bool,
    /// Frames per measurement of --bench.
    #[arg(long, default_value_t = 2000, requires = "bench")]
    bench_frames: u32,
}

fn run(args: Args) -> anyhow::Result<()> {
    if let Some(dir) = args.verify {
        let r = datagen::verify(&dir)?;
        println!(
            "{}: ok, {} episodes, {} frames, {}",
            dir.display(),
            r.episodes,
            r.frames,
            r.weather
        );
        return Ok(());
    }
    let config_path = args.config.context("--config is required")?;
    let mut cfg = DatagenConfig::load(&config_path)?;
    if let Some(output) = args.output {
        cfg.output = output;
    }
    if let Some(path) = args.preview {
        datagen::preview(&cfg, &path)?;
        println!("wrote {}", path.display());
        return Ok(());
    }
    if args.label_stats {
        for (kind, s) in datagen::label_stats(&cfg) {
            println!("{kind:?}: {} frames of {}", s.frames, config_path.display());
            println!("  |steer| < 0.05           {:.3}", s.straight_fraction);
            println!("  steer exactly 0          {:.3}", s.zero_fraction);
            println!(
                "  mean |steer|, std        {:.4}, {:.4}",
                s.mean_abs_steer, s.std_steer
            );
            for (lag, r) in &s.autocorrelation {
                println!("  autocorrelation lag {lag:<3}  {r:.3}");
            }
            println!("  mean |steer change|/step {:.4}", s.mean_abs_step_change);
            println!("  probe-correction rate    {:.3}", s.probe_correction_rate);
            println!("  noise-injected frames    {:.3}", s.noise_fraction);
            let bins: Vec<String> = s
                .edges
                .windows(2)
                .zip(&s.counts)
                .map(|(e, c)| format!("[{:+.2},{:+.2}) {c}", e[0], e[1]))
                .collect();
            println!("  histogram: {}", bins.join(" | "));
            println!(
                "{}",
                serde_json::json!({ "expert": format!("{kind:?}"), "stats": s })
            );
        }
        return Ok(());
    }
    if args.bench {
        let scratch = std::env::temp_dir().join(format!("datagen-bench-{}", std::process::id()));
        let report = datagen::bench(&cfg, args.bench_frames, &scratch);
        std::fs::remove_dir_all(&scratch).ok();
        let r = report?;
        println!(
            "datagen bench: {} frames of 128x128 RGB + depth + semantics, {} threads",
            r.frames, r.threads
        );
        println!(
            "  {:<44} {:>9.0} frames/s",
            "simulate + render, 1 thread", r.render_fps_one_thread
        );
        println!(
            "  {:<44} {:>9.0} frames/s",
            format!("simulate + render, {} threads", r.threads),
            r.render_fps_all_threads
        );
        println!(
            "  {:<44} {:>9.0} frames/s",
            "datagen incl. 3 PNGs + measurements", r.write_fps
        );
        println!(
            "  {:<44} {:>9.1} s",
            format!("this config ({} frames) at that rate", r.config_frames),
            r.config_estimate_s
        );
        println!(
            "{}",
            serde_json::to_string(&r).context("serialising the report")?
        );
        return Ok(());
    }
    if args.reuse && datagen::is_current(&cfg)? {
        println!(
            "{}: up to date with {}",
            cfg.output.display(),
            config_path.display()
        );
        return Ok(());
    }
    let outcome = datagen::run(
        &cfg,
        &config_path,
        &fusion_core::reporter::Reporter::terminal(),
    )?;
    for d in &outcome.datasets {
        println!(
            "{:<40} {:>4} episodes {:>6} frames  {}",
            d.dir.display(),
            d.episodes,
            d.frames,
            d.weather
        );
    }
    let frames: u64 = outcome.datasets.iter().map(|d| d.frames).sum();
    println!(
        "{frames} frames in {:.1} s ({:.0} frames/s)",
        outcome.seconds,
        frames as f64 / outcome.seconds
    );
    Ok(())
}

fn main() -> ExitCode {
    fusion_cli::finish(run(Args::parse()))
}
