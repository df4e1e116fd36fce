//! `datagen` through its binary: determinism, replay, labels, bad input.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use fusion_core::data::Dataset;
use fusion_sim::expert::NoiseConfig;
use fusion_sim::{record_expert, Rng, SimConfig, Simulator, Weather};

const TINY: &str = r#"
seed = 5
output = "OUT"
[train]
weather = "ClearNoon"
episodes = 2
frames_per_episode = 8
[test]
weathers = ["ClearNoon", "MidRainSunset"]
episodes = 2
frames_per_episode = 70
"#;

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap()
}

fn datagen(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_datagen"))
        .args(args)
        .current_dir(workspace_root())
        .output()
        .unwrap()
}

/// Writes `text` (with OUT replaced by `out`) as a config in `dir`.
fn write_config(dir: &Path, name: &str, text: &str, out: &Path) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text.replace("OUT", out.to_str().unwrap())).unwrap();
    path
}

/// Relative path -> bytes of every file under `root`.
fn tree(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                out.insert(
                    path.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&path).unwrap(),
                );
            }
        }
    }
    out
}

/// The error a failed run printed: one line, non-zero exit.
fn one_line_error(out: &Output) -> String {
    assert!(!out.status.success(), "expected failure, got success");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(
        stderr.trim_end().lines().count(),
        1,
        "not one line: {stderr}"
    );
    assert!(stderr.starts_with("error: "), "{stderr}");
    stderr
}

/// TINY in the town, driven and labelled by CARLA 0.8's autopilot.
fn tiny_town() -> (String, SimConfig) {
    let text = format!(
        "{TINY}[sim]\nworld = \"town\"\n[sim.expert]\nkind = \"autopilot\"\n\
         [sim.traffic]\noncoming_vehicles_per_km = 20.0\nlead_vehicles_per_km = 5.0\n\
         pedestrians_per_km = 40.0\nparked_vehicles_per_km = 10.0\ncrossings_per_km = 4.0\n\
         traffic_lights = true\n"
    );
    let mut sim = SimConfig {
        world: fusion_sim::WorldKind::Town,
        traffic: fusion_sim::traffic::TrafficConfig {
            oncoming_vehicles_per_km: 20.0,
            lead_vehicles_per_km: 5.0,
            pedestrians_per_km: 40.0,
            parked_vehicles_per_km: 10.0,
            crossings_per_km: 4.0,
            traffic_lights: true,
        },
        ..SimConfig::default()
    };
    sim.expert.kind = fusion_sim::expert::ExpertKind::Autopilot;
    (text, sim)
}

#[test]
fn same_config_gives_byte_identical_datasets_that_replay_and_label_turns() {
    check_identical_replay_and_turn_labels(TINY, &SimConfig::default());
}

#[test]
fn the_town_with_the_autopilot_is_byte_identical_replays_and_labels_turns() {
    let (text, sim) = tiny_town();
    check_identical_replay_and_turn_labels(&text, &sim);
}

fn check_identical_replay_and_turn_labels(text: &str, sim_cfg: &SimConfig) {
    // With traffic and lights the car may be held (at a red light, behind a
    // vehicle) for all of a short episode's turn window.
    let may_be_held = !sim_cfg.traffic.is_empty();
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    for out in [&a, &b] {
        let cfg = write_config(tmp.path(), "tiny.toml", text, out);
        let run = datagen(&["--config", cfg.to_str().unwrap()]);
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
    }
    let (ta, tb) = (tree(&a), tree(&b));
    assert_eq!(ta.keys().collect::<Vec<_>>(), tb.keys().collect::<Vec<_>>());
    assert!(ta == tb, "two runs of one config differ");
    assert!(ta.contains_key(Path::new("datagen.json")));

    // Every written frame is what the simulator renders from the recorded scenario.
    for dir in ["train", "test-ClearNoon", "test-MidRainSunset"] {
        let ds = Dataset::open(a.join(dir)).unwrap();
        let weather = ds.info().spec.weather;
        for (e, ep) in ds.episodes().iter().enumerate() {
            let info = &ds.info().episodes[e];
            let scenario = info
                .scenario
                .clone()
                .expect("simulator episodes record their scenario");
            let mut sim = Simulator::new(sim_cfg.clone(), weather, scenario.start);
            let noise = if dir == "train" {
                NoiseConfig::default()
            } else {
                NoiseConfig::off()
            };
            // The noise seed is not recorded, so replay test (noise-free) episodes exactly
            // and check the first frame of training episodes (before any noise acts).
            let frames = if dir == "train" { 1 } else { ep.len() as u32 };
            let mut rng = Rng::new(0);
            let mut i = 0;
            record_expert(&mut sim, frames, &noise, &mut rng, |frame, record| {
                assert_eq!(
                    ds.load_rgb(e, i).unwrap(),
                    frame.rgb,
                    "{dir} ep {e} frame {i} rgb"
                );
                assert_eq!(
                    ds.load_semantic(e, i).unwrap(),
                    frame.tags(ds.tag_set()),
                    "{dir} ep {e} frame {i}"
                );
                let depth = ds.load_depth(e, i).unwrap();
                for (got, want) in depth.iter().zip(&frame.depth_m) {
                    assert!((got - want).abs() <= 1e-3, "depth {got} vs {want}");
                }
                let m = &ep.measurements()[i];
                assert!((m.steer as f64 - record.steer).abs() < 1e-6);
                i += 1;
                Ok::<(), ()>(())
            })
            .unwrap();
        }
    }

    // Test labels: in [-1, 1]; CARLA's sign convention, positive = right.
    let ds = Dataset::open(a.join("test-ClearNoon")).unwrap();
    let mut turns_made = 0;
    for (e, ep) in ds.episodes().iter().enumerate() {
        let turn = ds.info().episodes[e]
            .scenario
            .as_ref()
            .unwrap()
            .turn
            .expect("test episodes are about a turn");
        let steers: Vec<f32> = ep.measurements().iter().map(|m| m.steer).collect();
        assert!(steers.iter().all(|s| (-1.0..=1.0).contains(s)));
        let peak = steers
            .iter()
            .cloned()
            .max_by(|a, b| a.abs().total_cmp(&b.abs()))
            .unwrap();
        let turned = match turn {
            fusion_sim::track::Turn::Right => peak > 0.1,
            fusion_sim::track::Turn::Left => peak < -0.1,
        };
        // Held: slowed far below any curve speed (4.8 m/s and up).
        let held = ep.measurements().iter().any(|m| m.speed < 2.0);
        assert!(
            turned || (may_be_held && held),
            "{turn:?} turn, peak steer {peak}, held {held}"
        );
        turns_made += turned as usize;
    }
    assert!(turns_made > 0, "no test episode made its turn");
}

#[test]
fn fusion_training_set_is_a_second_training_set_in_other_towns() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let text = TINY.replace(
        "frames_per_episode = 8\n",
        "frames_per_episode = 8\nfusion_episodes = 3\n",
    );
    let cfg = write_config(tmp.path(), "fusion.toml", &text, &out);
    let run = datagen(&["--config", cfg.to_str().unwrap()]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let towns = |dir: &str| -> Vec<u64> {
        let ds = Dataset::open(out.join(dir)).unwrap();
        assert_eq!(ds.info().spec.weather, Weather::ClearNoon, "{dir}");
        assert!(ds.episodes().iter().all(|ep| ep.len() == 8), "{dir}");
        ds.info()
            .episodes
            .iter()
            .map(|e| e.scenario.as_ref().unwrap().start.world_seed)
            .collect()
    };
    let (train, fusion) = (towns("train"), towns("train-fusion"));
    assert_eq!((train.len(), fusion.len()), (2, 3));
    assert!(
        fusion.iter().all(|t| !train.contains(t)),
        "train-fusion shares a town with train: {train:?} {fusion:?}"
    );
    // The training set's episodes are those written without the key
    // (dataset.json differs: it records the config).
    let plain = tmp.path().join("plain");
    let cfg = write_config(tmp.path(), "plain.toml", TINY, &plain);
    assert!(datagen(&["--config", cfg.to_str().unwrap()])
        .status
        .success());
    assert!(!plain.join("train-fusion").exists());
    assert!(
        tree(&plain.join("train/episodes")) == tree(&out.join("train/episodes")),
        "train/ changed when train-fusion/ was added"
    );
}

#[test]
fn committed_fixtures_regenerate_byte_identical() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ci");
    let run = datagen(&[
        "--config",
        "configs/ci/datagen.toml",
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let fresh = tree(&out);
    let committed = tree(&workspace_root().join("fixtures/ci"));
    let missing: Vec<_> = fresh
        .keys()
        .filter(|k| !committed.contains_key(*k))
        .collect();
    assert!(
        missing.is_empty(),
        "fixtures/ci lacks {missing:?}: regenerate it (fixtures/README.md)"
    );
    for (path, bytes) in &fresh {
        assert!(
            &committed[path] == bytes,
            "fixtures/ci/{} differs: regenerate it (fixtures/README.md)",
            path.display()
        );
    }
}

#[test]
fn bad_configs_fail_with_one_line_naming_file_and_field() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("never");
    let cases = [
        ("unknown-key.toml", TINY.replace("[test]", "[test]\nlead_in = 3.0"), "lead_in"),
        ("unknown-weather.toml", TINY.replace("\"MidRainSunset\"", "\"SunnyRain\""), "SunnyRain"),
        ("zero.toml", TINY.replace("episodes = 2\nframes_per_episode = 8", "episodes = 0\nframes_per_episode = 8"), "train.episodes"),
        ("negative.toml", TINY.replace("frames_per_episode = 70", "frames_per_episode = -70"), "test.frames_per_episode"),
        ("no-junctions.toml", TINY.replace("[test]", "[test]\nroute_junctions = 0"), "test.route_junctions"),
        ("unknown-world.toml", format!("{TINY}[sim]\nworld = \"Town07\"\n"), "\"sim.world\": unknown variant `Town07`"),
        ("unknown-expert.toml", format!("{TINY}[sim.expert]\nkind = \"human\"\n"), "\"sim.expert.kind\": unknown variant `human`"),
        (
            "dense-traffic.toml",
            format!("{TINY}[sim.traffic]\npedestrians_per_km = 9000.0\n"),
            "sim.traffic.pedestrians_per_km",
        ),
        (
            "tiny-town.toml",
            format!("{}[sim.town]\nblocks_x = 1\nblocks_y = 1\n", tiny_town().0),
            "sim.town.blocks_x",
        ),
        (
            "zero-camera.toml",
            format!("{TINY}\n[sim.camera]\nwidth = 0\nheight = 128\nfov_deg = 90.0\n[sim.camera.mount]\nx = 2.0\ny = 0.0\nz = 1.4\npitch_deg = -15.0\nyaw_deg = 0.0\nroll_deg = 0.0\n"),
            "sim.camera.width",
        ),
    ];
    for (name, text, field) in cases {
        let cfg = write_config(tmp.path(), name, &text, &out);
        let err = one_line_error(&datagen(&["--config", cfg.to_str().unwrap()]));
        assert!(err.contains(name), "{name}: {err}");
        assert!(err.contains(field), "{name}: {err}");
        assert!(!out.exists(), "{name}: wrote output");
    }
}

/// `datagen --bench` (issue 12's speed check: before and after a change in
/// one run) measures simulate + render and the full write on the config's
/// world and writes nothing: positive rates in its JSON line, no output
/// folder, its scratch folder removed.
#[test]
fn bench_reports_the_rates_and_leaves_nothing_behind() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("never");
    let cfg = write_config(tmp.path(), "bench.toml", &tiny_town().0, &out);
    let child = Command::new(env!("CARGO_BIN_EXE_datagen"))
        .args([
            "--config",
            cfg.to_str().unwrap(),
            "--bench",
            "--bench-frames",
            "16",
        ])
        .current_dir(workspace_root())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let scratch = std::env::temp_dir().join(format!("datagen-bench-{}", child.id()));
    let run = child.wait_with_output().unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let stdout = String::from_utf8(run.stdout).unwrap();
    let report: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(report["frames"], 16, "{stdout}");
    for key in [
        "render_fps_one_thread",
        "render_fps_all_threads",
        "write_fps",
    ] {
        assert!(report[key].as_f64().unwrap() > 0.0, "{key}: {stdout}");
    }
    assert!(!out.exists(), "the bench wrote the config's output");
    assert!(!scratch.exists(), "{} left behind", scratch.display());
}

#[test]
fn an_existing_output_is_refused_and_left_untouched() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("data");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("precious.txt"), "keep me").unwrap();
    let cfg = write_config(tmp.path(), "tiny.toml", TINY, &out);
    let err = one_line_error(&datagen(&["--config", cfg.to_str().unwrap()]));
    assert!(
        err.contains(out.to_str().unwrap()) && err.contains("already exists"),
        "{err}"
    );
    let left = tree(&out);
    assert_eq!(left.len(), 1);
    assert_eq!(left[Path::new("precious.txt")], b"keep me");
}

#[test]
fn verify_reports_corrupt_png_and_truncated_measurements() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("d");
    let cfg = write_config(tmp.path(), "tiny.toml", TINY, &out);
    assert!(datagen(&["--config", cfg.to_str().unwrap()])
        .status
        .success());
    let train = out.join("train");
    let ok = datagen(&["--verify", train.to_str().unwrap()]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );

    let png = train.join("episodes/0001/depth/000003.png");
    std::fs::write(&png, b"\x89PNG\r\n\x1a\nnot really").unwrap();
    let err = one_line_error(&datagen(&["--verify", train.to_str().unwrap()]));
    assert!(err.contains("episodes/0001/depth/000003.png"), "{err}");

    let test = out.join("test-ClearNoon");
    let jsonl = test.join("episodes/0000/measurements.jsonl");
    let text = std::fs::read_to_string(&jsonl).unwrap();
    let cut = text.len() - 40;
    std::fs::write(&jsonl, &text[..cut]).unwrap();
    let err = one_line_error(&datagen(&["--verify", test.to_str().unwrap()]));
    assert!(err.contains("measurements.jsonl line"), "{err}");
}

#[test]
fn reuse_skips_a_current_output_and_refuses_a_stale_one() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("d");
    let cfg = write_config(tmp.path(), "tiny.toml", TINY, &out);
    assert!(datagen(&["--config", cfg.to_str().unwrap(), "--reuse"])
        .status
        .success());
    let before = tree(&out);
    let again = datagen(&["--config", cfg.to_str().unwrap(), "--reuse"]);
    assert!(again.status.success());
    assert!(String::from_utf8_lossy(&again.stdout).contains("up to date"));
    assert!(tree(&out) == before);
    let changed = write_config(
        tmp.path(),
        "changed.toml",
        &TINY.replace("seed = 5", "seed = 6"),
        &out,
    );
    let err = one_line_error(&datagen(&[
        "--config",
        changed.to_str().unwrap(),
        "--reuse",
    ]));
    assert!(err.contains("different datagen config"), "{err}");
    assert!(tree(&out) == before);
}

#[test]
fn a_killed_run_leaves_no_output_and_the_rerun_records_it_whole() {
    // Enough frames that the kill lands mid-run (~1 s of recording).
    let text = TINY.replace("frames_per_episode = 70", "frames_per_episode = 400");
    let tmp = tempfile::tempdir().unwrap();
    let (out, whole) = (tmp.path().join("data"), tmp.path().join("whole"));
    let staging = tmp.path().join("data.partial");
    let cfg = write_config(tmp.path(), "tiny.toml", &text, &out);
    let mut child = Command::new(env!("CARGO_BIN_EXE_datagen"))
        .args(["--config", cfg.to_str().unwrap()])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let waited = std::time::Instant::now();
    while !staging.join("train").exists() && waited.elapsed().as_secs() < 30 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(staging.exists(), "the kill came too late to test anything");
    assert!(!out.exists(), "a killed run must leave no output folder");

    let rerun = datagen(&["--config", cfg.to_str().unwrap()]);
    assert!(
        rerun.status.success(),
        "{}",
        String::from_utf8_lossy(&rerun.stderr)
    );
    assert!(
        String::from_utf8_lossy(&rerun.stdout).contains("interrupted run")
            || String::from_utf8_lossy(&rerun.stderr).contains("interrupted run")
    );
    assert!(!staging.exists());
    // The same config file (datagen.json and dataset.json name it).
    let cfg_whole = write_config(tmp.path(), "tiny.toml", &text, &whole);
    assert!(datagen(&["--config", cfg_whole.to_str().unwrap()])
        .status
        .success());
    // Every file as an uninterrupted run writes it (datagen.json names
    // its own config file, which differs here).
    let (got, want) = (tree(&out), tree(&whole));
    assert_eq!(
        got.keys().collect::<Vec<_>>(),
        want.keys().collect::<Vec<_>>()
    );
    for (name, bytes) in &got {
        if name != Path::new("datagen.json") {
            assert!(bytes == &want[name], "{} differs", name.display());
        }
    }
}
