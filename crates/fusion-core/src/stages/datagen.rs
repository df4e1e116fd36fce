//! Stage 0: record datasets with the built-in simulator.
//!
//! Writes `<output>/train/` (expert drives with steering noise, in the
//! training weather), with `train.fusion_episodes > 0` a second such set in
//! other towns, `<output>/train-fusion/` (the fusion heads' training data),
//! and one `<output>/test-<Weather>/` per test weather
//! (noise-free drives starting `lead_in_m` before a left or right turn; the
//! same drives in every weather, so only the appearance differs). Episodes
//! are recorded in parallel, each atomically; `datagen.json`, written last,
//! marks the output complete. Same config => byte-identical output.

use std::path::{Path, PathBuf};
use std::time::Instant;

use fusion_sim::expert::{ExpertKind, NoiseConfig};
use fusion_sim::labels::{self, LabelStats};
use fusion_sim::render::{Renderer, ViewPose};
use fusion_sim::sim::expert_labels;
use fusion_sim::sim::{route_of, turn_starts};
use fusion_sim::track::Turn;
use fusion_sim::weather::Atmosphere;
use fusion_sim::WorldKind;
use fusion_sim::{record_expert, Frame, Record, Rng, Scenario, Simulator, Weather};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde::Serialize;

use crate::config::datagen::DatagenConfig;
use crate::data::io::write_bytes_atomic;
use crate::data::palette::{depth_gray, tag_colour};
use crate::data::{DatasetSpec, DatasetWriter, EpisodeInfo, EpisodeScenario, Measurement, Pose};
use crate::error::{Error, Result};
use crate::reporter::Reporter;

/// Name of the completion marker and provenance record in the output folder.
pub const DATAGEN_JSON: &str = "datagen.json";

/// Random streams, so that train and test draws never overlap.
const TRAIN_STREAM: u64 = 0x7472_6169_6e00_0000;
const TEST_STREAM: u64 = 0x7465_7374_0000_0000;
const FUSION_TRAIN_STREAM: u64 = 0x6675_7369_6f6e_0000;

/// One episode to record.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodePlan {
    pub id: String,
    pub scenario: EpisodeScenario,
    pub frames: u32,
    pub noise: NoiseConfig,
    pub noise_seed: u64,
}

/// One dataset folder to write.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetPlan {
    pub dir: PathBuf,
    pub weather: Weather,
    pub episodes: Vec<EpisodePlan>,
}

impl DatasetPlan {
    pub fn frames(&self) -> u64 {
        self.episodes.iter().map(|e| e.frames as u64).sum()
    }
}

fn drive_length(cfg: &DatagenConfig, frames: u32) -> f64 {
    frames as f64 * cfg.sim.vehicle.cruise_speed * cfg.sim.vehicle.dt_s
}

/// Training drives: a new town each, starting anywhere near the road's start.
fn plan_train(cfg: &DatagenConfig) -> DatasetPlan {
    plan_training_set(cfg, cfg.train_dir(), cfg.train.episodes, TRAIN_STREAM)
}

/// `episodes` training drives into `dir`, drawn from random stream `stream`.
fn plan_training_set(cfg: &DatagenConfig, dir: PathBuf, episodes: u32, stream: u64) -> DatasetPlan {
    let t = &cfg.train;
    let episodes = (0..episodes)
        .map(|i| {
            let mut rng = Rng::derive(cfg.seed ^ stream, i as u64);
            let start_s = rng.range(5.0, 60.0);
            let start = Scenario {
                world_seed: rng.next_u64(),
                track_length_m: start_s + drive_length(cfg, t.frames_per_episode) + 120.0,
                start_s,
                start_offset_m: rng.range(-t.start_offset_max_m, t.start_offset_max_m),
                start_speed: cfg.sim.vehicle.cruise_speed * rng.range(0.6, 1.0),
            };
            EpisodePlan {
                id: format!("{i:04}"),
                scenario: EpisodeScenario {
                    start,
                    turn: None,
                    turn_start_s: None,
                },
                frames: t.frames_per_episode,
                noise: t.noise.clone(),
                noise_seed: rng.next_u64(),
            }
        })
        .collect();
    DatasetPlan {
        dir,
        weather: t.weather,
        episodes,
    }
}

/// Test drives: alternately a left and a right turn, each in its own town.
fn plan_test_episodes(cfg: &DatagenConfig) -> Vec<EpisodePlan> {
    let t = &cfg.test;
    (0..t.episodes)
        .map(|i| {
            let want = if i % 2 == 0 { Turn::Left } else { Turn::Right };
            let mut rng = Rng::derive(cfg.seed ^ TEST_STREAM, i as u64);
            // The first turn of a town goes either way; the second goes back.
            // Redraw the town in the rare case neither fits the lead-in.
            loop {
                let world_seed = rng.next_u64();
                let length = t.lead_in_m + 400.0 + drive_length(cfg, t.frames_per_episode);
                let turn = turn_starts(&cfg.sim, world_seed, length)
                    .into_iter()
                    .find(|&(s, dir)| dir == want && s >= t.lead_in_m + 5.0);
                if let Some((turn_s, _)) = turn {
                    let start_s = turn_s - t.lead_in_m;
                    let Some(length) = test_route_length(cfg, world_seed, start_s, length) else {
                        continue;
                    };
                    let start = Scenario {
                        world_seed,
                        track_length_m: length,
                        start_s,
                        start_offset_m: 0.0,
                        start_speed: cfg.sim.vehicle.cruise_speed,
                    };
                    return EpisodePlan {
                        id: format!("{i:04}"),
                        scenario: EpisodeScenario {
                            start,
                            turn: Some(want),
                            turn_start_s: Some(turn_s),
                        },
                        frames: t.frames_per_episode,
                        noise: NoiseConfig::off(),
                        noise_seed: 0,
                    };
                }
            }
        })
        .collect()
}

/// Road past the last junction a test route must pass, metres: room for
/// the closed loop's exit margin on the street beyond (a design choice).
const ROUTE_TAIL_M: f64 = 40.0;

/// The route length of a test drive starting at `start_s` in the world of
/// `world_seed`: on the staircase `search_length` (what the turn was found
/// in); in the town long enough for the recorded frames and for
/// `test.route_junctions` junctions after the start, plus [`ROUTE_TAIL_M`].
/// None when the town's routes never reach that many (redraw the town).
fn test_route_length(
    cfg: &DatagenConfig,
    world_seed: u64,
    start_s: f64,
    search_length: f64,
) -> Option<f64> {
    if cfg.sim.world == WorldKind::Staircase {
        return Some(search_length);
    }
    let wanted = cfg.test.route_junctions as usize;
    // The recorded frames and the turn they were placed before.
    let frames_end =
        start_s + drive_length(cfg, cfg.test.frames_per_episode).max(cfg.test.lead_in_m);
    // A route of a longer length begins with the route of a shorter one
    // (the same exits are drawn in the same order), so growing the length
    // keeps the turn the episode was placed before.
    let mut length = search_length;
    while length < 20_000.0 {
        let route = route_of(&cfg.sim, world_seed, length);
        let last_exit = route
            .junctions
            .iter()
            .filter(|j| j.s_entry >= start_s)
            .nth(wanted - 1)
            .map(|j| j.s_exit);
        if let Some(exit) = last_exit {
            return Some(frames_end.max(exit) + ROUTE_TAIL_M);
        }
        length *= 2.0;
    }
    None
}

/// Every dataset `cfg` asks for, in writing order.
pub fn plan(cfg: &DatagenConfig) -> Vec<DatasetPlan> {
    let test_episodes = plan_test_episodes(cfg);
    let mut plans = vec![plan_train(cfg)];
    if cfg.train.fusion_episodes > 0 {
        plans.push(plan_training_set(
            cfg,
            cfg.train_fusion_dir(),
            cfg.train.fusion_episodes,
            FUSION_TRAIN_STREAM,
        ));
    }
    for &weather in &cfg.test.weathers {
        plans.push(DatasetPlan {
            dir: cfg.test_dir(weather),
            weather,
            episodes: test_episodes.clone(),
        });
    }
    plans
}

fn measurement(record: &Record, weather: Weather) -> Measurement {
    let mut m = Measurement::new(
        record.frame,
        record.steer as f32,
        record.throttle as f32,
        record.brake as f32,
        record.speed as f32,
        weather,
        Pose {
            x: record.x as f32,
            y: record.y as f32,
            z: 0.0,
            yaw_deg: record.yaw_deg as f32,
        },
    );
    m.lateral_offset_m = Some(record.lane.lateral_offset_m as f32);
    m.heading_error_deg = Some(record.lane.heading_error_deg as f32);
    m.executed_steer = Some(record.executed_steer as f32);
    m.noise_active = Some(record.noise_active);
    m
}

fn record_episode(
    cfg: &DatagenConfig,
    writer: &DatasetWriter,
    weather: Weather,
    ep: &EpisodePlan,
    progress: &ProgressBar,
) -> Result<EpisodeInfo> {
    let mut out = writer.episode(&ep.id)?;
    let mut sim = Simulator::new(cfg.sim.clone(), weather, ep.scenario.start);
    let mut rng = Rng::new(ep.noise_seed);
    record_expert(&mut sim, ep.frames, &ep.noise, &mut rng, |frame, record| {
        progress.inc(1);
        out.write_frame(frame, &measurement(record, weather))
    })?;
    let mut info = out.finish()?;
    info.scenario = Some(ep.scenario.clone());
    Ok(info)
}

/// What a finished run wrote.
#[derive(Debug, Clone, Serialize)]
pub struct DatasetSummary {
    pub dir: PathBuf,
    pub weather: Weather,
    pub episodes: usize,
    pub frames: u64,
}

#[derive(Debug, Clone)]
pub struct Outcome {
    pub datasets: Vec<DatasetSummary>,
    pub seconds: f64,
}

/// The config that made a dataset, as recorded in it. The output folder is
/// left out: it says where the data went, not what it is, and leaving it out
/// lets a regenerated copy elsewhere be byte-identical.
fn provenance(cfg: &DatagenConfig, config_path: &Path) -> serde_json::Value {
    let mut config = serde_json::to_value(cfg).expect("config serialises");
    if let Some(map) = config.as_object_mut() {
        map.remove("output");
    }
    serde_json::json!({ "config_file": config_path.display().to_string(), "config": config })
}

fn progress_bar(total: u64, reporter: &Reporter) -> ProgressBar {
    let bar = reporter.bar(total);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg:>22} [{bar:30}] {pos}/{len} frames  {per_sec}  eta {eta}",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    bar
}

/// The `source` recorded in `dataset.json`.
pub fn source_name() -> String {
    format!("fusion-sim {}", env!("CARGO_PKG_VERSION"))
}

/// Records every dataset of `cfg`. Refuses if `cfg.output` exists.
pub fn run(cfg: &DatagenConfig, config_path: &Path, reporter: &Reporter) -> Result<Outcome> {
    let started = Instant::now();
    if cfg.output.symlink_metadata().is_ok() {
        return Err(Error::AlreadyExists {
            path: cfg.output.clone(),
        });
    }
    // Everything is recorded into `<output>.partial` and renamed into place
    // last, so a killed run leaves no `<output>` that blocks the rerun; the
    // rerun removes the leftover staging folder (ours by name) first.
    let staging = staging_dir(&cfg.output);
    if staging.symlink_metadata().is_ok() {
        std::fs::remove_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
        reporter.line(format!(
            "datagen removed {}, left by an interrupted run",
            staging.display()
        ));
    }
    let staged = DatagenConfig {
        output: staging.clone(),
        ..cfg.clone()
    };
    let plans = plan(&staged);
    let total: u64 = plans.iter().map(DatasetPlan::frames).sum();
    let bar = progress_bar(total, reporter);
    let generator = provenance(cfg, config_path);
    let mut datasets = Vec::new();
    for plan in &plans {
        bar.set_message(
            plan.dir
                .file_name()
                .map_or(String::new(), |n| n.to_string_lossy().into_owned()),
        );
        let mut spec = DatasetSpec::new(&source_name(), cfg.tag_set, cfg.sim.camera, plan.weather);
        spec.max_steer_deg = cfg.sim.vehicle.max_steer_deg as f32;
        spec.frames_per_second = (1.0 / cfg.sim.vehicle.dt_s).round() as u32;
        spec.seed = Some(cfg.seed);
        spec.generator = Some(generator.clone());
        let writer = DatasetWriter::create(&plan.dir, spec)?;
        let episodes = plan
            .episodes
            .par_iter()
            .map(|ep| record_episode(cfg, &writer, plan.weather, ep, &bar))
            .collect::<Result<Vec<_>>>()?;
        let info = writer.finish(episodes)?;
        datasets.push(DatasetSummary {
            dir: plan.dir.clone(),
            weather: plan.weather,
            episodes: info.episode_count(),
            frames: info.frame_count(),
        });
    }
    bar.finish_and_clear();
    let record = serde_json::json!({
        "generator": source_name(),
        "provenance": provenance(cfg, config_path),
        "datasets": datasets.iter().map(|d| serde_json::json!({
            "dir": d.dir.file_name().map(|n| n.to_string_lossy().into_owned()),
            "weather": d.weather,
            "episodes": d.episodes,
            "frames": d.frames,
        })).collect::<Vec<_>>(),
    });
    let json = serde_json::to_string_pretty(&record).expect("datagen record serialises");
    write_bytes_atomic(&staging.join(DATAGEN_JSON), json.as_bytes())?;
    std::fs::rename(&staging, &cfg.output).map_err(|e| Error::io(&cfg.output, e))?;
    for d in &mut datasets {
        if let Some(name) = d.dir.file_name() {
            d.dir = cfg.output.join(name);
        }
    }
    Ok(Outcome {
        datasets,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The folder a run records into before it renames it to `output`.
pub fn staging_dir(output: &Path) -> PathBuf {
    let mut name = output.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    output.with_file_name(name)
}

/// Whether `cfg.output` already holds a complete datagen output made from
/// this same configuration (so a pipeline may skip the stage). `Ok(false)`
/// when there is no output; an error when there is one that is incomplete or
/// was made from a different configuration.
pub fn is_current(cfg: &DatagenConfig) -> Result<bool> {
    if cfg.output.symlink_metadata().is_err() {
        return Ok(false);
    }
    let record_path = cfg.output.join(DATAGEN_JSON);
    let text = match std::fs::read_to_string(&record_path) {
        Ok(text) => text,
        Err(_) => {
            return Err(Error::invalid(
                &cfg.output,
                format!("exists but has no {DATAGEN_JSON}: an interrupted datagen run? remove it and run again"),
            ))
        }
    };
    let record: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::Syntax {
        path: record_path.clone(),
        line: Some(e.line()),
        msg: e.to_string(),
    })?;
    let wanted = provenance(cfg, Path::new(""))["config"].clone();
    if record["provenance"]["config"] != wanted {
        return Err(Error::invalid(
            &cfg.output,
            "exists but was made from a different datagen config; remove it, or choose another output",
        ));
    }
    Ok(true)
}

// ------------------------------------------------------------ preview

/// Columns of the contact sheet.
const PREVIEW_COLUMNS: usize = 4;
/// Pixel scale of the contact sheet.
const PREVIEW_SCALE: u32 = 2;

/// Writes a contact sheet PNG: one column per test drive (at the turn
/// entry), rows ClearNoon RGB, MidRainSunset RGB, depth (CARLA's
/// logarithmic view) and semantics (CARLA's palette). Depth and semantics
/// are shared by both weathers: they are the same pixels.
pub fn preview(cfg: &DatagenConfig, path: &Path) -> Result<()> {
    let cam = cfg.sim.camera;
    let (w, h) = (cam.width, cam.height);
    let episodes = plan_test_episodes(&DatagenConfig {
        test: crate::config::datagen::TestSetConfig {
            episodes: PREVIEW_COLUMNS as u32,
            ..cfg.test.clone()
        },
        ..cfg.clone()
    });
    let weathers = [Weather::ClearNoon, Weather::MidRainSunset];
    let rows = weathers.len() as u32 + 2;
    let gap = 2;
    let sheet_w = PREVIEW_COLUMNS as u32 * (w + gap) - gap;
    let sheet_h = rows * (h + gap) - gap;
    let mut sheet = image::RgbImage::from_pixel(sheet_w, sheet_h, image::Rgb([255, 255, 255]));
    for (col, ep) in episodes.iter().enumerate() {
        // Drive the expert up to the turn entry, then look.
        let mut sim = Simulator::new(cfg.sim.clone(), Weather::ClearNoon, ep.scenario.start);
        let steps = (cfg.test.lead_in_m * 0.8
            / (cfg.sim.vehicle.cruise_speed * cfg.sim.vehicle.dt_s)) as u32;
        for _ in 0..steps {
            let steer = sim.expert_steer();
            sim.step(steer);
        }
        let car = *sim.car();
        let pose = ViewPose {
            x: car.x,
            y: car.y,
            yaw: car.yaw,
            track_s: sim.lane_status().s,
        };
        let mut renderer = Renderer::new(cam);
        let mut frame = Frame::new(w, h);
        let x0 = col as u32 * (w + gap);
        for (row, &weather) in weathers.iter().enumerate() {
            renderer.render(
                sim.world(),
                pose,
                &Atmosphere::of(weather),
                col as u64,
                &mut frame,
            );
            let y0 = row as u32 * (h + gap);
            for (i, px) in frame.rgb.chunks_exact(3).enumerate() {
                let (x, y) = (i as u32 % w, i as u32 / w);
                sheet.put_pixel(x0 + x, y0 + y, image::Rgb([px[0], px[1], px[2]]));
            }
        }
        let tags = frame.tags(cfg.tag_set);
        for (i, (&depth, &tag)) in frame.depth_m.iter().zip(&tags).enumerate() {
            let (x, y) = (i as u32 % w, i as u32 / w);
            let g = depth_gray(depth);
            sheet.put_pixel(x0 + x, 2 * (h + gap) + y, image::Rgb([g, g, g]));
            sheet.put_pixel(
                x0 + x,
                3 * (h + gap) + y,
                image::Rgb(tag_colour(cfg.tag_set, tag)),
            );
        }
    }
    let big = image::imageops::resize(
        &sheet,
        sheet_w * PREVIEW_SCALE,
        sheet_h * PREVIEW_SCALE,
        image::imageops::FilterType::Nearest,
    );
    let mut png = Vec::new();
    big.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| Error::Image {
            path: path.into(),
            msg: e.to_string(),
        })?;
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    }
    write_bytes_atomic(path, &png)
}

// ------------------------------------------------------------ label statistics

/// Steering-label statistics of the training set `cfg` plans (same towns,
/// starts and noise), once for each built-in expert, without rendering.
pub fn label_stats(cfg: &DatagenConfig) -> Vec<(ExpertKind, LabelStats)> {
    let plan = plan_train(cfg);
    [ExpertKind::PurePursuit, ExpertKind::Autopilot]
        .into_iter()
        .map(|kind| {
            let mut sim_cfg = cfg.sim.clone();
            sim_cfg.expert.kind = kind;
            let episodes: Vec<Vec<Record>> = plan
                .episodes
                .par_iter()
                .map(|ep| {
                    let mut sim = Simulator::new(sim_cfg.clone(), plan.weather, ep.scenario.start);
                    let mut rng = Rng::new(ep.noise_seed);
                    expert_labels(&mut sim, ep.frames, &ep.noise, &mut rng)
                })
                .collect();
            (kind, labels::label_stats(&episodes))
        })
        .collect()
}

// ------------------------------------------------------------ benchmark

/// Figures of [`bench`].
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub frames: u32,
    pub threads: usize,
    /// Simulate + render RGB, depth and semantics, one thread.
    pub render_fps_one_thread: f64,
    /// The same on every rayon thread.
    pub render_fps_all_threads: f64,
    /// Full datagen (render + encode three PNGs + measurements + rename), all threads.
    pub write_fps: f64,
    /// Every frame the benched config records (training, fusion-training
    /// and test sets), and the seconds that takes at `write_fps`.
    pub config_frames: u64,
    pub config_estimate_s: f64,
}

fn render_frames(cfg: &DatagenConfig, ep: &EpisodePlan, frames: u32) -> u32 {
    let mut sim = Simulator::new(cfg.sim.clone(), Weather::MidRainSunset, ep.scenario.start);
    let mut checksum = 0u32;
    for _ in 0..frames {
        checksum = checksum.wrapping_add(sim.observe().rgb[0] as u32);
        let steer = sim.expert_steer();
        if sim.step(steer).end_of_road {
            sim.reset(ep.scenario.start);
        }
    }
    checksum
}

/// Measures rendering and writing speed on `cfg`'s scenes. Writes into
/// `scratch` (which must not exist) and leaves it there for the caller to remove.
pub fn bench(cfg: &DatagenConfig, frames: u32, scratch: &Path) -> Result<BenchReport> {
    let threads = rayon::current_num_threads();
    let plan = plan_train(cfg);
    let ep = &plan.episodes[0];
    // Warm up caches and the allocator.
    render_frames(cfg, ep, 20);

    let t = Instant::now();
    std::hint::black_box(render_frames(cfg, ep, frames));
    let one = frames as f64 / t.elapsed().as_secs_f64();

    let per_thread = frames.div_ceil(threads as u32);
    let t = Instant::now();
    let sums: Vec<u32> = (0..threads)
        .into_par_iter()
        .map(|_| render_frames(cfg, ep, per_thread))
        .collect();
    std::hint::black_box(sums);
    let all = (per_thread * threads as u32) as f64 / t.elapsed().as_secs_f64();

    // A real datagen run of about `frames` frames.
    let episodes = (threads as u32 * 4).max(1);
    let mut write_cfg = cfg.clone();
    write_cfg.output = scratch.to_path_buf();
    write_cfg.train.episodes = episodes;
    write_cfg.train.frames_per_episode = frames.div_ceil(episodes);
    write_cfg.test.episodes = 1;
    write_cfg.test.frames_per_episode = 1;
    write_cfg.test.weathers = vec![Weather::ClearNoon];
    let t = Instant::now();
    let outcome = run(&write_cfg, Path::new("bench"), &Reporter::silent())?;
    let written: u64 = outcome.datasets.iter().map(|d| d.frames).sum();
    let write_fps = written as f64 / t.elapsed().as_secs_f64();
    let config_frames = u64::from(cfg.train.episodes + cfg.train.fusion_episodes)
        * u64::from(cfg.train.frames_per_episode)
        + cfg.test.weathers.len() as u64
            * u64::from(cfg.test.episodes)
            * u64::from(cfg.test.frames_per_episode);
    Ok(BenchReport {
        frames,
        threads,
        render_fps_one_thread: one,
        render_fps_all_threads: all,
        write_fps,
        config_frames,
        config_estimate_s: config_frames as f64 / write_fps,
    })
}

// ------------------------------------------------------------ verify

/// What [`verify`] checked.
#[derive(Debug, Clone, Serialize)]
pub struct VerifyReport {
    pub episodes: usize,
    pub frames: u64,
    pub weather: Weather,
}

/// Opens the dataset at `path` and decodes every frame of every modality,
/// so that a recording (from CARLA or elsewhere) can be checked before a
/// training run trips over it. The first problem found is the error.
pub fn verify(path: &Path) -> Result<VerifyReport> {
    let dataset = crate::data::Dataset::open(path)?;
    let samples: Vec<_> = dataset.samples().collect();
    samples
        .par_iter()
        .try_for_each(|s| dataset.load_frame(s.episode, s.index).map(drop))?;
    Ok(VerifyReport {
        episodes: dataset.episodes().len(),
        frames: samples.len() as u64,
        weather: dataset.info().spec.weather,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    /// The quick profile's datagen config.
    fn quick() -> DatagenConfig {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/quick/datagen.toml");
        DatagenConfig::load(path).unwrap()
    }

    /// Test routes go on through `test.route_junctions` junctions after the
    /// start, each left by a legal exit, along a continuous road; the
    /// recorded frames per episode and the turn the episode starts before
    /// stay what they were.
    #[test]
    fn test_routes_pass_several_junctions_by_legal_exits() {
        let mut cfg = quick();
        cfg.test.episodes = 4;
        let wanted = cfg.test.route_junctions as usize;
        assert!(wanted >= 3, "the quick profile drives several junctions");
        for ep in plan_test_episodes(&cfg) {
            assert_eq!(ep.frames, cfg.test.frames_per_episode);
            let sc = ep.scenario.start;
            let route = route_of(&cfg.sim, sc.world_seed, sc.track_length_m);
            let ahead: Vec<_> = route
                .junctions
                .iter()
                .filter(|j| j.s_entry >= sc.start_s)
                .collect();
            assert!(
                ahead.len() >= wanted,
                "{}: {} junctions",
                ep.id,
                ahead.len()
            );
            let town = fusion_sim::sim::build_world(&cfg.sim, sc.world_seed, sc.track_length_m)
                .town
                .expect("a town");
            for j in &ahead {
                assert!(j.legal_exits == 2 || j.legal_exits == 3);
                // The route leaves by a street of the town (a legal exit).
                for s in [j.s_exit + 2.0, j.s_exit + 8.0] {
                    let (p, _) = route.track.point_at(s, cfg.sim.track.right_lane_offset());
                    assert!(town.on_road(p), "{}: off road past a junction", ep.id);
                }
            }
            for pair in route.track.segments.windows(2) {
                assert!((pair[0].end_s() - pair[1].s0).abs() < 1e-9);
                let (end, _) = pair[0].pose_at(pair[0].length);
                assert!((end[0] - pair[1].start[0]).hypot(end[1] - pair[1].start[1]) < 1e-9);
            }
            // The turn the episode was placed before is still where it was.
            let turn_s = ep.scenario.turn_start_s.expect("a turn");
            let turns = route.track.turns();
            assert!(turns
                .iter()
                .any(|&(s, t)| s == turn_s && Some(t) == ep.scenario.turn));
            assert!(route.track.length() >= sc.start_s + drive_length(&cfg, ep.frames));
        }
    }
}
