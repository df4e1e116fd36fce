//! Shared helpers of the binary-level tests: tiny datasets recorded with the
//! built-in simulator, configs written next to them, and running a stage
//! binary through `CARGO_BIN_EXE_*`.

#![allow(dead_code)]

pub mod ci_runs;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use fusion_core::data::{DatasetSpec, DatasetWriter, Measurement, Pose};
use fusion_sim::expert::NoiseConfig;
use fusion_sim::{record_expert, CameraSpec, Rng, Scenario, SimConfig, Simulator, TagSet, Weather};

/// Records `episodes` expert drives of `frames` frames each (128x128, CARLA
/// 0.8 tags) into a new dataset folder `root`; towns and starts from `seed`.
pub fn write_dataset(root: &Path, weather: Weather, episodes: usize, frames: u32, seed: u64) {
    let mut spec = DatasetSpec::new(
        "fusion-sim test",
        TagSet::Carla08,
        CameraSpec::default(),
        weather,
    );
    spec.seed = Some(seed);
    let writer = DatasetWriter::create(root, spec).expect("create dataset");
    let mut infos = Vec::new();
    for e in 0..episodes {
        let mut rng = Rng::derive(seed, e as u64);
        let scenario = Scenario {
            world_seed: seed * 1000 + e as u64,
            track_length_m: 400.0,
            start_s: rng.range(5.0, 200.0),
            start_offset_m: rng.range(-0.4, 0.4),
            start_speed: 5.0,
        };
        let mut sim = Simulator::new(SimConfig::default(), weather, scenario);
        let mut ep = writer.episode(&format!("{e:04}")).expect("episode");
        let noise = NoiseConfig {
            start_probability: 0.1,
            ..NoiseConfig::default()
        };
        record_expert(&mut sim, frames, &noise, &mut rng, |frame, r| {
            let pose = Pose {
                x: r.x as f32,
                y: r.y as f32,
                z: 0.0,
                yaw_deg: r.yaw_deg as f32,
            };
            let mut m = Measurement::new(
                r.frame,
                r.steer.clamp(-1.0, 1.0) as f32,
                r.throttle.clamp(0.0, 1.0) as f32,
                r.brake.clamp(0.0, 1.0) as f32,
                r.speed.max(0.0) as f32,
                weather,
                pose,
            );
            m.executed_steer = Some(r.executed_steer as f32);
            m.noise_active = Some(r.noise_active);
            m.lateral_offset_m = Some(r.lane.lateral_offset_m as f32);
            m.heading_error_deg = Some(r.lane.heading_error_deg as f32);
            ep.write_frame(frame, &m)
        })
        .expect("record");
        infos.push(ep.finish().expect("finish episode"));
    }
    writer.finish(infos).expect("finish dataset");
}

/// The repository root (configs/labels lives there).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Runs a stage binary with `args`.
pub fn run(bin: &str, args: &[&str]) -> Output {
    Command::new(bin)
        .args(args)
        .output()
        .expect("run the stage binary")
}

/// Asserts the run failed with exactly one stderr line containing every
/// string of `wanted`; returns that line.
pub fn assert_one_line_error(out: &Output, wanted: &[&str]) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "expected failure; stderr: {stderr}");
    assert_eq!(out.status.code(), Some(1), "stderr: {stderr}");
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "one line expected, got: {stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    for w in wanted {
        assert!(lines[0].contains(w), "{w:?} not in: {stderr}");
    }
    assert!(!stderr.contains("panicked"), "{stderr}");
    lines[0].to_string()
}

/// Writes `text` to `path` (creating parents) and returns the path as a string.
pub fn write(path: &Path, text: &str) -> String {
    if let Some(p) = path.parent() {
        std::fs::create_dir_all(p).expect("mkdir");
    }
    std::fs::write(path, text).expect("write");
    path.display().to_string()
}

/// Names and bytes of every tensor of a safetensors file, sorted by name:
/// the weights, without the metadata (which records the run folder).
pub fn tensors(path: &Path) -> Vec<(String, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("a safetensors file");
    let mut v: Vec<(String, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.data().to_vec()))
        .collect();
    v.sort();
    v
}
