//! The evaluation report, assembled (docs/evaluation.md): open-loop
//! predictions of every head under every sensor configuration, the paper's
//! Huber table, segmentation quality, closed-loop drives and the ablation,
//! written as `report.json` / `report.md` / `predictions.csv`.

use std::collections::BTreeMap;
use std::path::Path;

use fusion_sim::{SimConfig, Weather};
use rayon::prelude::*;

use super::artifacts::{sim_config, Head, Producers, TestSet};
use super::catalogue::{self, HeadView, SetView};
use super::closed_loop::{drive_seeing, summarise, DriveResult};
use super::figures::{
    catalogue_heatmap, class_colours, colourise, multiplier_traces, trajectory_figure,
};
use super::metrics::{huber, std_dev};
use super::plots;
use super::policy::{Blank, FrameSteerer};
use super::predict::{check_finite, predict, predict_depth_net, segment_set, targets, Predictions};
use super::report::*;
use super::tables::Table;
use crate::config::eval::{EvalConfig, Sensors};
use crate::data::{Images, LabelRemap};
use crate::error::{Error, Result};
use crate::models::{FusionHead, FusionMode};
use crate::reporter::Reporter;
use crate::runtime::Phases;

/// The weather of a test set, as the report names it.
fn weather_name(s: &TestSet) -> String {
    s.weather.name().to_string()
}

const VIDEO_NOTES: [&str; 9] = [
    "turn made",
    "turn made (RGB blanked)",
    "turn made (depth blanked)",
    "turn made using depth",
    "turn made (RGB blanked)",
    "fails: leaves the trajectory, hits the sidewalk",
    "multiplier model, both sensors",
    "multiplier model, depth only",
    "multiplier model, RGB only",
];

/// Everything one evaluation is about, loaded and checked
/// ([`super::artifacts`]).
#[derive(Clone, Copy)]
pub struct Evaluation<'a> {
    pub cfg: &'a EvalConfig,
    pub config_path: &'a Path,
    pub remap: &'a LabelRemap,
    pub producers: &'a Producers,
    pub heads: &'a [Head],
    pub sets: &'a [TestSet],
}

/// Writes the report and every figure into `out`, timing each section in
/// `phases` ([`CLOSED_LOOP_PHASE`] is the closed loop); returns the report
/// and the closed-loop steps driven.
pub fn write_report(
    ev: &Evaluation<'_>,
    out: &Path,
    reporter: &Reporter,
    phases: &mut Phases,
) -> Result<(Report, u64)> {
    let cfg = ev.cfg;
    let mut notes = Vec::new();
    let preds = phases.time("open loop", || open_loop(ev, out))?;
    let main = cfg
        .models
        .iter()
        .position(|m| m.name == cfg.main_model)
        .expect("validated");
    let huber_table = paper_table(ev, main, &preds);
    let segmentation = phases.time("segmentation", || segmentation_quality(ev, out))?;
    let traces = match &cfg.traces_model {
        None => {
            notes.push("no traces_model configured: multiplier traces skipped".into());
            None
        }
        Some(name) => phases.time("traces", || {
            multiplier_traces(cfg, name, ev.heads, ev.sets, &preds, out, &mut notes)
        })?,
    };
    let (closed_loop, steps) = phases.time(CLOSED_LOOP_PHASE, || {
        closed_loop(ev, main, out, reporter, &mut notes)
    })?;
    let ablation = phases.time("ablation", || ablation(ev, &preds))?;
    let catalogue = phases.time("catalogue", || {
        failure_catalogue(cfg, ev.producers, ev.heads, ev.sets, out, &mut notes)
    })?;

    let report = Report {
        generator: format!("evaluate {}", env!("CARGO_PKG_VERSION")),
        config_file: ev.config_path.display().to_string(),
        inputs: inputs(ev),
        huber: huber_table,
        segmentation,
        traces,
        closed_loop,
        ablation,
        catalogue,
        notes,
    };
    phases.time("report files", || -> Result<()> {
        let json = serde_json::to_string_pretty(&report)
            .map_err(|e| Error::Compute(format!("report to JSON: {e}")))?;
        crate::data::io::write_bytes_atomic(&out.join("report.json"), json.as_bytes())?;
        crate::data::io::write_bytes_atomic(&out.join("report.md"), report.to_markdown().as_bytes())
    })?;
    Ok((report, steps))
}

/// The phase name of the closed loop in [`write_report`]'s timings.
pub const CLOSED_LOOP_PHASE: &str = "closed loop";

/// Open loop: every head, seed, test set and sensor configuration, keyed
/// (model entry, seed, test set, sensors); also written as `predictions.csv`.
fn open_loop(ev: &Evaluation<'_>, out: &Path) -> Result<Predictions> {
    let mut preds: Predictions = BTreeMap::new();
    let mut csv = Table::new(
        "predictions.csv",
        &[
            "model",
            "mode",
            "seed",
            "episode",
            "frame",
            "weather",
            "sensors",
            "target",
            "prediction",
            "m_d",
            "m_e",
        ],
    )?;
    for h in ev.heads {
        let entry = &ev.cfg.models[h.entry];
        for (si, set) in ev.sets.iter().enumerate() {
            let t = targets(set);
            for &sensors in &ev.cfg.sensors {
                let (steer, mult, gate) = predict(&h.head, set, sensors)?;
                check_finite(&steer, &h.path, set, sensors)?;
                for (i, (&target, &pred)) in t.iter().zip(&steer).enumerate() {
                    let id = set.dataset.sample(i).expect("sample index in range");
                    let frame = set.dataset.measurement(id).map_or(0, |m| m.frame);
                    let (md, me) = mult.as_ref().map_or((String::new(), String::new()), |m| {
                        (format!("{}", m[i][0]), format!("{}", m[i][1]))
                    });
                    csv.row(&[
                        entry.name.clone(),
                        mode_name(entry.mode).to_string(),
                        h.seed.to_string(),
                        set.dataset.episode(id.episode).id().to_string(),
                        frame.to_string(),
                        weather_name(set),
                        sensors.name().to_string(),
                        target.to_string(),
                        pred.to_string(),
                        md,
                        me,
                    ])?;
                }
                preds.insert((h.entry, h.seed, si, sensors), (steer, mult, gate));
            }
        }
    }
    csv.write(out)?;
    Ok(preds)
}

/// The mean of the seeds' gate shares (`None` unless every seed has one).
fn mean_gate_share(shares: impl Iterator<Item = Option<GateShare>>) -> Option<GateShare> {
    let shares: Vec<GateShare> = shares.collect::<Option<_>>()?;
    let n = shares.len();
    (n > 0).then(|| {
        let mean = |f: fn(&GateShare) -> f64| shares.iter().map(f).sum::<f64>() / n as f64;
        GateShare {
            depth: mean(|g| g.depth),
            rgb: mean(|g| g.rgb),
            prior: mean(|g| g.prior),
        }
    })
}

/// The paper's table: the main model's first seed, the best cell of each
/// weather marked.
fn paper_table(ev: &Evaluation<'_>, main: usize, preds: &Predictions) -> HuberTable {
    let main_seed = ev
        .heads
        .iter()
        .find(|h| h.entry == main)
        .map(|h| h.seed)
        .expect("main model loaded");
    let mut cells = Vec::new();
    for &sensors in &ev.cfg.sensors {
        for (si, set) in ev.sets.iter().enumerate() {
            let (steer, _, _) = &preds[&(main, main_seed, si, sensors)];
            cells.push(HuberCell {
                sensors: sensors.name().into(),
                weather: weather_name(set),
                samples: steer.len(),
                huber_e3: huber(steer, &targets(set), 1.0) * 1e3,
                paper_e3: paper_huber_e3(sensors.name(), set.weather.name()),
                best: false,
            });
        }
    }
    for set in ev.sets {
        let w = weather_name(set);
        let best = cells
            .iter()
            .filter(|c| c.weather == w)
            .map(|c| c.huber_e3)
            .fold(f64::INFINITY, f64::min);
        for c in cells.iter_mut().filter(|c| c.weather == w) {
            c.best = c.huber_e3 == best;
        }
    }
    HuberTable {
        model: ev.cfg.main_model.clone(),
        cells,
    }
}

/// Segmentation quality per test set, and the reconstruction figure (RGB,
/// ground truth and the decoder's guess for a few evenly spaced frames).
fn segmentation_quality(ev: &Evaluation<'_>, out: &Path) -> Result<Vec<SegQuality>> {
    let remap = ev.remap;
    let colours = class_colours(remap);
    let mut segmentation = Vec::new();
    let mut figure_rows = Vec::new();
    for set in ev.sets {
        let n = set.images.n;
        let k = ev.cfg.reconstruction_samples.min(n);
        let keep: Vec<usize> = (0..k)
            .map(|j| (j * n) / k.max(1) + n / (2 * k.max(1)))
            .map(|i| i.min(n - 1))
            .collect();
        let (confusion, kept) =
            segment_set(ev.producers, set, remap.class_count(), ev.cfg.batch, &keep)?;
        let iou = confusion.iou();
        segmentation.push(SegQuality {
            weather: weather_name(set),
            samples: n,
            classes: remap
                .class_names()
                .iter()
                .zip(&iou)
                .map(|(c, v)| ClassIou {
                    class: c.clone(),
                    iou: *v,
                })
                .collect(),
            miou: confusion.mean_iou(),
            pixel_accuracy: confusion.pixel_accuracy(),
        });
        let px = set.images.side * set.images.side;
        let (mut rgb_row, mut truth_row, mut recon_row) = (Vec::new(), Vec::new(), Vec::new());
        for (&i, guess) in keep.iter().zip(&kept) {
            let chw = &set.images.rgb[i * 3 * px..(i + 1) * 3 * px];
            rgb_row.push(
                (0..px)
                    .flat_map(|q| [chw[q], chw[px + q], chw[2 * px + q]])
                    .collect(),
            );
            truth_row.push(colourise(
                &set.images.labels[i * px..(i + 1) * px],
                &colours,
            ));
            recon_row.push(colourise(guess, &colours));
        }
        figure_rows.extend([rgb_row, truth_row, recon_row]);
    }
    let side = ev.sets[0].images.side as u32;
    plots::image_grid(&out.join("reconstruction.png"), &figure_rows, side, side, 2)?;
    Ok(segmentation)
}

/// The closed loop: the paper's nine videos, each driven over the test
/// set's recorded scenarios; returns the cases and the steps driven.
///
/// The drives of every video run in one parallel pass over the thread pool
/// (each drive is independent of the others), and are then summarised
/// video by video in the order of [`closed_loop_cases`], so the report does
/// not depend on which thread drove what.
fn closed_loop(
    ev: &Evaluation<'_>,
    main: usize,
    out: &Path,
    reporter: &Reporter,
    notes: &mut Vec<String>,
) -> Result<(Vec<ClosedLoopCase>, u64)> {
    let cfg = ev.cfg;
    let mut steps = 0u64;
    let mut cases_out = Vec::new();
    if !cfg.closed_loop.enabled {
        return Ok((cases_out, steps));
    }
    // The videos to drive, each with its test set, simulator and scenarios
    // (none when one of its episodes has no scenario: then it has no drives).
    struct Video<'s> {
        video: u32,
        entry: usize,
        weather: Weather,
        sensors: Sensors,
        set: &'s TestSet,
        sim: SimConfig,
        head: &'s FusionHead,
        scenarios: Vec<crate::data::EpisodeScenario>,
    }
    let mut videos = Vec::new();
    for (video, entry, weather, sensors) in closed_loop_cases(cfg, main, ev.heads) {
        let Some(set) = ev.sets.iter().find(|s| s.weather == weather) else {
            continue;
        };
        let Some(sim) = sim_config(&set.dataset) else {
            notes.push(format!(
                "{}: not recorded by the built-in simulator: no closed loop",
                set.path.display()
            ));
            break;
        };
        let head = ev
            .heads
            .iter()
            .find(|h| h.entry == entry)
            .expect("case models are loaded");
        let n_eps = cfg
            .closed_loop
            .episodes
            .unwrap_or(usize::MAX)
            .min(set.dataset.episodes().len());
        let scenarios = (0..n_eps)
            .map(|e| set.dataset.info().episodes[e].scenario.clone())
            .collect::<Option<Vec<_>>>()
            .unwrap_or_default();
        videos.push(Video {
            video,
            entry,
            weather,
            sensors,
            set,
            sim,
            head: &head.head,
            scenarios,
        });
    }
    let jobs: Vec<(usize, usize)> = videos
        .iter()
        .enumerate()
        .flat_map(|(v, x)| (0..x.scenarios.len()).map(move |e| (v, e)))
        .collect();
    let mut driven: Vec<DriveResult> = jobs
        .into_par_iter()
        .map(|(v, e)| {
            let x = &videos[v];
            drive_model(
                &x.sim,
                x.weather,
                &x.scenarios[e],
                cfg,
                ev.producers,
                x.head,
                x.sensors,
            )
        })
        .collect();
    let mut rest = driven.drain(..);
    for x in &videos {
        let results: Vec<DriveResult> = rest.by_ref().take(x.scenarios.len()).collect();
        steps += results.iter().map(|r| r.steps as u64).sum::<u64>();
        let summary = summarise(&results);
        let (video, weather, sensors) = (x.video, x.weather, x.sensors);
        reporter.progress(format!(
            "evaluate: closed loop {video}: {} {weather} {}: {}/{} turns",
            cfg.models[x.entry].name,
            sensors.name(),
            summary.successes,
            summary.drives
        ));
        trajectory_figure(
            &out.join(format!("trajectories-{video}.png")),
            x.set,
            &x.sim,
            &results,
            video,
            &cfg.models[x.entry].name,
            sensors,
        )?;
        cases_out.push(ClosedLoopCase {
            video,
            model: cfg.models[x.entry].name.clone(),
            weather: weather.name().into(),
            sensors: sensors.name().into(),
            summary,
            paper: VIDEO_NOTES[(video - 1) as usize].into(),
        });
    }
    Ok((cases_out, steps))
}

/// The ablation: every model over its seeds, plus the depth net itself.
fn ablation(ev: &Evaluation<'_>, preds: &Predictions) -> Result<Vec<AblationRow>> {
    let (cfg, p, sets) = (ev.cfg, ev.producers, ev.sets);
    let mut ablation = Vec::new();
    for (i, entry) in cfg.models.iter().enumerate() {
        let seeds: Vec<u64> = ev
            .heads
            .iter()
            .filter(|h| h.entry == i)
            .map(|h| h.seed)
            .collect();
        let mut cells = Vec::new();
        for (si, set) in sets.iter().enumerate() {
            for &sensors in &cfg.sensors {
                let cell: Vec<_> = seeds
                    .iter()
                    .map(|&s| &preds[&(i, s, si, sensors)])
                    .collect();
                let losses: Vec<f64> = cell
                    .iter()
                    .map(|p| huber(&p.0, &targets(set), 1.0) * 1e3)
                    .collect();
                cells.push(AblationCell {
                    weather: weather_name(set),
                    sensors: sensors.name().into(),
                    mean_e3: losses.iter().sum::<f64>() / losses.len() as f64,
                    std_e3: std_dev(&losses),
                    gate: mean_gate_share(cell.iter().map(|p| p.2)),
                });
            }
        }
        ablation.push(AblationRow {
            model: entry.name.clone(),
            mode: mode_name(entry.mode).into(),
            seeds: seeds.len(),
            cells,
        });
    }
    let mut cells = Vec::new();
    for set in sets {
        for &sensors in &cfg.sensors {
            let pred = predict_depth_net(p, set, sensors)?;
            check_finite(&pred, Path::new(&p.depth_file.path), set, sensors)?;
            cells.push(AblationCell {
                weather: weather_name(set),
                sensors: sensors.name().into(),
                mean_e3: huber(&pred, &targets(set), 1.0) * 1e3,
                std_e3: 0.0,
                gate: None,
            });
        }
    }
    ablation.push(AblationRow {
        model: "depth net (stage 2)".into(),
        mode: "depth-only".into(),
        seeds: 1,
        cells,
    });
    Ok(ablation)
}

/// What the report was made from: the producers, test sets and head files.
fn inputs(ev: &Evaluation<'_>) -> Inputs {
    let cfg = ev.cfg;
    Inputs {
        seg: ev.producers.seg_file.clone(),
        depth: ev.producers.depth_file.clone(),
        test_sets: ev
            .sets
            .iter()
            .map(|s| TestSetRef {
                path: s.path.display().to_string(),
                weather: weather_name(s),
                episodes: s.dataset.episodes().len(),
                samples: s.images.n,
            })
            .collect(),
        models: ev
            .heads
            .iter()
            .map(|h| ModelRef {
                name: cfg.models[h.entry].name.clone(),
                mode: mode_name(cfg.models[h.entry].mode).into(),
                seed: h.seed,
                file: FileRef {
                    path: h.path.display().to_string(),
                    sha256: h.sha256.clone(),
                },
            })
            .collect(),
    }
}

/// The catalogue over the training weather's test set, and its heatmap.
fn failure_catalogue(
    cfg: &EvalConfig,
    p: &Producers,
    heads: &[Head],
    sets: &[TestSet],
    out: &Path,
    notes: &mut Vec<String>,
) -> Result<Option<Catalogue>> {
    let Some(base) = sets.iter().position(|s| !s.bank.rgb_slots.is_empty()) else {
        notes.push("no test set of the training weather: failure catalogue skipped".into());
        return Ok(None);
    };
    let inputs = catalogue::Inputs {
        sets: sets
            .iter()
            .map(|s| SetView {
                weather: s.weather.name().into(),
                bank: &s.bank,
                targets: targets(s),
                episode: &s.images.episode,
                rgb_training: s.rgb_training.clone(),
                depth_training: s.depth_training.clone(),
            })
            .collect(),
        base,
        heads: heads
            .iter()
            .map(|h| HeadView {
                entry: h.entry,
                seed: h.seed,
                head: &h.head,
            })
            .collect(),
        models: cfg.models.iter().map(|m| m.name.clone()).collect(),
        rgb_only: cfg
            .models
            .iter()
            .position(|m| m.mode == FusionMode::RgbOnly),
        depth_net: &p.depth,
    };
    let c = catalogue::run(&inputs)?;
    catalogue_heatmap(&c, &out.join("catalogue.png"))?;
    Ok(Some(c))
}

fn mode_name(mode: FusionMode) -> &'static str {
    match mode {
        FusionMode::Conditional => "conditional",
        FusionMode::Multiplier => "multiplier",
        FusionMode::Naive => "naive",
        FusionMode::WeightedSum => "weighted-sum",
        FusionMode::RgbOnly => "rgb-only",
        FusionMode::HealthConditional => "health-conditional",
    }
}

/// The paper's nine videos: (video, model entry, weather, sensors).
fn closed_loop_cases(
    cfg: &EvalConfig,
    main: usize,
    heads: &[Head],
) -> Vec<(u32, usize, Weather, Sensors)> {
    let mut cases = Vec::new();
    let mut video = 1;
    for weather in [Weather::ClearNoon, Weather::MidRainSunset] {
        for sensors in Sensors::ALL {
            cases.push((video, main, weather, sensors));
            video += 1;
        }
    }
    if let Some(t) = cfg
        .traces_model
        .as_ref()
        .and_then(|t| cfg.models.iter().position(|m| &m.name == t))
    {
        for sensors in Sensors::ALL {
            cases.push((video, t, Weather::ClearNoon, sensors));
            video += 1;
        }
    }
    cases.retain(|c| cfg.sensors.contains(&c.3) && heads.iter().any(|h| h.entry == c.1));
    cases
}

fn drive_model(
    sim: &SimConfig,
    weather: Weather,
    scenario: &crate::data::EpisodeScenario,
    cfg: &EvalConfig,
    p: &Producers,
    head: &FusionHead,
    sensors: Sensors,
) -> DriveResult {
    let blank = Blank {
        rgb: !sensors.rgb_works(),
        depth: !sensors.depth_works(),
    };
    // One steerer per drive: a blanked sensor's producer pass runs once.
    let mut steerer = FrameSteerer::new(&p.seg, &p.depth, head, blank);
    // A blanked RGB camera is never looked at: its frames go unshaded.
    let colour = !blank.rgb;
    drive_seeing(
        sim,
        weather,
        scenario,
        &cfg.closed_loop.drive,
        colour,
        |frame| {
            let images = Images::from_frame(frame, p.max_depth_m);
            steerer.steer(&images).map_or(0.0, |out| out.steer)
        },
    )
}
