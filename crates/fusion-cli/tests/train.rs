//! The training stages end to end, through their binaries, on tiny datasets
//! recorded by the simulator inside the test: outputs and their tensor-name
//! contract, resume equals an uninterrupted run (file bytes), frozen producers
//! untouched by fusion-train, and one test per kind of bad input (exit code 1,
//! one stderr line naming the file and field, no output written).

mod common;

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{assert_one_line_error, repo_root, run, write, write_dataset};
use fusion_sim::Weather;

const SEG: &str = env!("CARGO_BIN_EXE_seg-train");
const DEPTH: &str = env!("CARGO_BIN_EXE_depth-train");
const FUSION: &str = env!("CARGO_BIN_EXE_fusion-train");

/// A dataset and trained seg / depth runs shared by the tests of this binary.
struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
    data: PathBuf,
    seg: PathBuf,
    depth: PathBuf,
}

fn labels() -> String {
    repo_root()
        .join("configs/labels/carla-0.8.toml")
        .display()
        .to_string()
}

fn seg_toml(data: &Path, run_dir: &Path, epochs: u64) -> String {
    format!(
        "run_dir = {:?}\ntrain_data = {:?}\nlabels = {:?}\n[training]\nepochs = {epochs}\nbatch_size = 8\nval_fraction = 0.34\n",
        run_dir,
        data,
        labels()
    )
}

fn depth_toml(data: &Path, run_dir: &Path, epochs: u64) -> String {
    format!(
        "run_dir = {:?}\ntrain_data = {:?}\nmax_depth_m = 50.0\n[training]\nepochs = {epochs}\nbatch_size = 4\nval_fraction = 0.34\npatience = 0\n",
        run_dir, data
    )
}

fn fusion_toml(f: &Fixture, run_dir: &Path, mode: &str, epochs: u64, extra: &str) -> String {
    format!(
        "run_dir = {:?}\ntrain_data = {:?}\n{extra}\n[seg]\nweights = {:?}\n[depth]\nweights = {:?}\n[head]\nmode = {mode:?}\n[training]\nepochs = {epochs}\nbatch_size = 4\nval_fraction = 0.34\npatience = 0\n",
        run_dir,
        f.data,
        f.seg.join("seg.safetensors"),
        f.depth.join("depth.safetensors")
    )
}

fn ok(out: &std::process::Output) {
    assert!(
        out.status.success(),
        "stdout: {}\nstderr: {}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        let data = root.join("train");
        write_dataset(&data, Weather::ClearNoon, 3, 8, 5);
        let seg = root.join("runs/seg");
        let cfg = write(&root.join("seg.toml"), &seg_toml(&data, &seg, 1));
        ok(&run(SEG, &["--config", &cfg]));
        let depth = root.join("runs/depth");
        let cfg = write(&root.join("depth.toml"), &depth_toml(&data, &depth, 2));
        ok(&run(DEPTH, &["--config", &cfg]));
        Fixture {
            _dir: dir,
            root,
            data,
            seg,
            depth,
        }
    })
}

/// `name [shape]` of every tensor of a safetensors file, sorted.
fn tensor_list(path: &Path) -> Vec<String> {
    let bytes = fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut v: Vec<String> = st
        .tensors()
        .iter()
        .map(|(n, t)| format!("{n} {:?}", t.shape()))
        .collect();
    v.sort();
    v
}

fn metadata(path: &Path) -> std::collections::HashMap<String, String> {
    let bytes = fs::read(path).unwrap();
    let (_, m) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    m.metadata().clone().unwrap_or_default()
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn seg_output_has_the_contract_names_and_reports_iou() {
    let f = fixture();
    let list = tensor_list(&f.seg.join("seg.safetensors"));
    let want = [
        "decoder.deconv1.bias [64]",
        "decoder.deconv1.weight [128, 64, 4, 4]",
        "decoder.deconv2.bias [32]",
        "decoder.deconv2.weight [64, 32, 4, 4]",
        "decoder.deconv3.bias [16]",
        "decoder.deconv3.weight [32, 16, 4, 4]",
        "decoder.deconv4.bias [8]",
        "decoder.deconv4.weight [16, 8, 4, 4]",
        "decoder.fc.bias [8192]",
        "decoder.fc.weight [8192, 64]",
        "encoder.conv1.bias [16]",
        "encoder.conv1.weight [16, 3, 4, 4]",
        "encoder.conv2.bias [32]",
        "encoder.conv2.weight [32, 16, 4, 4]",
        "encoder.conv3.bias [64]",
        "encoder.conv3.weight [64, 32, 4, 4]",
        "encoder.conv4.bias [128]",
        "encoder.conv4.weight [128, 64, 4, 4]",
        "encoder.fc.bias [64]",
        "encoder.fc.weight [64, 8192]",
    ];
    assert_eq!(list, want);
    assert_eq!(
        metadata(&f.seg.join("seg.safetensors"))["fusion.stage"],
        "seg"
    );
    let m = json(&f.seg.join("metrics.json"));
    assert_eq!(m["status"], "done");
    let miou = m["val"]["metrics"]["miou"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&miou));
    assert!(m["val"]["metrics"]["iou"]["road"].is_number());
    assert_eq!(m["history"]["epochs"].as_array().unwrap().len(), 1);
    for file in ["config.json", "checkpoint.safetensors", "best.safetensors"] {
        assert!(f.seg.join(file).is_file(), "{file}");
    }
}

#[test]
fn depth_output_has_the_contract_names_and_reports_the_baseline() {
    let f = fixture();
    let list = tensor_list(&f.depth.join("depth.safetensors"));
    let want = [
        "control.fc1.bias [10]",
        "control.fc1.weight [10, 5]",
        "control.fc2.bias [1]",
        "control.fc2.weight [1, 10]",
        "perception.conv1.bias [5]",
        "perception.conv1.weight [5, 1, 5, 5]",
        "perception.conv2.bias [5]",
        "perception.conv2.weight [5, 5, 5, 5]",
        "perception.conv3.bias [5]",
        "perception.conv3.weight [5, 5, 5, 5]",
    ];
    assert_eq!(list, want);
    let md = metadata(&f.depth.join("depth.safetensors"));
    assert_eq!(md["fusion.stage"], "depth");
    assert_eq!(md["fusion.max_depth_m"], "50");
    let m = json(&f.depth.join("metrics.json"));
    assert!(m["val"]["metrics"]["huber"].is_number());
    assert!(m["val"]["metrics"]["baseline_mean_steer_huber"].is_number());
}

#[test]
fn depth_resume_gives_the_same_bytes_as_an_uninterrupted_run() {
    let f = fixture();
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let run_dir = dir.path().join("run");
    let cfg = write(
        &dir.path().join("d.toml"),
        &depth_toml(&f.data, &run_dir, 3),
    );
    ok(&run(DEPTH, &["--config", &cfg]));
    let full = fs::read(run_dir.join("depth.safetensors")).unwrap();
    fs::rename(&run_dir, dir.path().join("full")).unwrap();
    ok(&run(DEPTH, &["--config", &cfg, "--stop-after", "1"]));
    assert!(run_dir.join("checkpoint.safetensors").is_file());
    assert!(!run_dir.join("depth.safetensors").exists());
    ok(&run(
        DEPTH,
        &["--config", &cfg, "--resume", "--stop-after", "2"],
    ));
    ok(&run(DEPTH, &["--config", &cfg, "--resume"]));
    assert!(fs::read(run_dir.join("depth.safetensors")).unwrap() == full);
    let m = json(&run_dir.join("metrics.json"));
    assert_eq!(m["history"]["epochs"].as_array().unwrap().len(), 3);
}

#[test]
fn fusion_resume_is_bit_identical_and_producers_stay_untouched() {
    let f = fixture();
    let seg_file = f.seg.join("seg.safetensors");
    let depth_file = f.depth.join("depth.safetensors");
    let (seg_before, depth_before) = (fs::read(&seg_file).unwrap(), fs::read(&depth_file).unwrap());
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let run_dir = dir.path().join("run");
    let cfg = write(
        &dir.path().join("f.toml"),
        &fusion_toml(f, &run_dir, "conditional", 4, ""),
    );
    ok(&run(FUSION, &["--config", &cfg]));
    let out = run_dir.join("fusion.safetensors");
    let full = fs::read(&out).unwrap();
    fs::rename(&run_dir, dir.path().join("full")).unwrap();
    ok(&run(FUSION, &["--config", &cfg, "--stop-after", "2"]));
    ok(&run(FUSION, &["--config", &cfg, "--resume"]));
    assert!(fs::read(&out).unwrap() == full, "resumed != uninterrupted");
    assert!(
        fs::read(&seg_file).unwrap() == seg_before,
        "seg.safetensors changed"
    );
    assert!(
        fs::read(&depth_file).unwrap() == depth_before,
        "depth.safetensors changed"
    );
    // Provenance: the sha256 of each frozen input.
    let md = metadata(&out);
    let inputs: serde_json::Value = serde_json::from_str(&md["fusion.inputs"]).unwrap();
    use sha2::Digest;
    let hex = |b: &[u8]| {
        sha2::Sha256::digest(b)
            .iter()
            .map(|x| format!("{x:02x}"))
            .collect::<String>()
    };
    assert_eq!(inputs["seg"]["sha256"], hex(&seg_before));
    assert_eq!(inputs["depth"]["sha256"], hex(&depth_before));
    assert_eq!(md["fusion.stage"], "fusion");
    let m = json(&run_dir.join("metrics.json"));
    for k in [
        "huber_both",
        "huber_depth_only",
        "huber_rgb_only",
        "huber_rgb_swapped",
    ] {
        assert!(m["val"]["metrics"][k].is_number(), "{k}");
    }
}

#[test]
fn fusion_heads_have_the_contract_names() {
    let f = fixture();
    let cases: [(&str, &[&str]); 4] = [
        (
            "conditional",
            &[
                "conditional.fc1.bias [10]",
                "conditional.fc1.weight [10, 69]",
                "conditional.fc2.bias [1]",
                "conditional.fc2.weight [1, 10]",
                "control.fc1.bias [10]",
                "control.fc1.weight [10, 70]",
            ],
        ),
        (
            "multiplier",
            &[
                "control.fc1.bias [10]",
                "control.fc1.weight [10, 69]",
                "multiplier.depth.bias [1]",
                "multiplier.depth.weight [1, 5]",
                "multiplier.embedding.bias [1]",
                "multiplier.embedding.weight [1, 64]",
            ],
        ),
        (
            "naive",
            &["control.fc1.bias [10]", "control.fc1.weight [10, 69]"],
        ),
        (
            "weighted-sum",
            &[
                "control.fc1.bias [10]",
                "control.fc1.weight [10, 16]",
                "gate.bias [2]",
                "gate.weight [2, 32]",
                "project.depth.bias [16]",
                "project.depth.weight [16, 5]",
                "project.embedding.bias [16]",
                "project.embedding.weight [16, 64]",
            ],
        ),
    ];
    for (mode, names) in cases {
        let dir = tempfile::tempdir_in(&f.root).unwrap();
        let run_dir = dir.path().join("run");
        let cfg = write(
            &dir.path().join("f.toml"),
            &fusion_toml(f, &run_dir, mode, 1, ""),
        );
        ok(&run(FUSION, &["--config", &cfg]));
        let mut want: Vec<String> = names.iter().map(|s| s.to_string()).collect();
        want.extend([
            "control.fc2.bias [1]".into(),
            "control.fc2.weight [1, 10]".into(),
            "standardise.depth.mean [5]".into(),
            "standardise.depth.std [5]".into(),
            "standardise.embedding.mean [64]".into(),
            "standardise.embedding.std [64]".into(),
        ]);
        want.sort();
        assert_eq!(
            tensor_list(&run_dir.join("fusion.safetensors")),
            want,
            "{mode}"
        );
    }
}

/// The f32 values of tensor `name` of a safetensors file.
fn tensor_values(path: &Path, name: &str) -> Vec<f32> {
    let bytes = fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor(name).unwrap();
    t.data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[test]
fn fusion_head_is_standardised_with_the_training_split_statistics() {
    use fusion_core::data::Dataset;
    use fusion_core::data::{Images, Wanted};
    use fusion_core::features::extract_features;
    use fusion_core::stages::fusion::{load_config, load_producers};
    use fusion_core::train::split_for_training;
    let f = fixture();
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let run_dir = dir.path().join("run");
    let cfg_path = write(
        &dir.path().join("f.toml"),
        &fusion_toml(f, &run_dir, "conditional", 3, ""),
    );
    ok(&run(FUSION, &["--config", &cfg_path]));
    let out = run_dir.join("fusion.safetensors");
    // The reference: the same producers' features of the same training split.
    let cfg = load_config(Path::new(&cfg_path), &Default::default()).unwrap();
    let producers = load_producers(&cfg, Path::new(&cfg_path)).unwrap();
    let ds = Dataset::open(&cfg.train_data).unwrap();
    let wanted = Wanted {
        rgb: true,
        labels: None,
        depth_max_m: Some(cfg.depth.max_depth_m),
    };
    let images = Images::load(&ds, wanted).unwrap();
    let dev = candle_core::Device::Cpu;
    let cache = extract_features(&producers.seg, &producers.depth, &images, 8, &dev).unwrap();
    let split = split_for_training(&ds, &images, &cfg.training).unwrap();
    assert!(!split.val.is_empty());
    let want = cache.input_stats(&split.train);
    let all: Vec<usize> = (0..images.n).collect();
    let close = |a: &[f32], b: &[f32]| {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(x, y)| (x - y).abs() <= 1e-5 * (1.0 + y.abs()))
    };
    let got = tensor_values(&out, "standardise.embedding.mean");
    assert!(close(&got, &want.embedding_mean));
    assert!(!close(&got, &cache.input_stats(&all).embedding_mean));
    assert!(close(
        &tensor_values(&out, "standardise.embedding.std"),
        &want.embedding_std
    ));
    assert!(close(
        &tensor_values(&out, "standardise.depth.mean"),
        &want.depth_mean
    ));
    let std = tensor_values(&out, "standardise.depth.std");
    assert!(close(&std, &want.depth_std));
    assert!(std.iter().all(|&s| s > 0.0));
}

#[test]
fn same_config_same_weights() {
    let f = fixture();
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let mut files = Vec::new();
    for name in ["a", "b"] {
        let run_dir = dir.path().join("run");
        let cfg = write(
            &dir.path().join("f.toml"),
            &fusion_toml(f, &run_dir, "multiplier", 2, ""),
        );
        ok(&run(FUSION, &["--config", &cfg]));
        files.push(fs::read(run_dir.join("fusion.safetensors")).unwrap());
        fs::rename(&run_dir, dir.path().join(name)).unwrap();
    }
    assert!(files[0] == files[1], "same config, different weights");
}

/// depth-train and seg-train with the decoded cache off, then building it,
/// then reading it: the same weight bytes every time, and the log says which.
#[test]
fn the_decoded_cache_changes_no_bit() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("train");
    write_dataset(&data, Weather::ClearNoon, 3, 6, 9);
    // Files changed in the last 2 s are never cached (racy timestamps).
    std::thread::sleep(std::time::Duration::from_millis(2300));
    for (bin, toml, file) in [
        (
            DEPTH,
            depth_toml as fn(&Path, &Path, u64) -> String,
            "depth.safetensors",
        ),
        (SEG, seg_toml, "seg.safetensors"),
    ] {
        let _ = fs::remove_dir_all(data.join(".cache"));
        let run_dir = dir.path().join("run");
        let cfg = write(&dir.path().join("c.toml"), &toml(&data, &run_dir, 1));
        let mut files = Vec::new();
        for (cache, says) in [
            ("off", "samples decoded in"),
            ("on", "(cached in"),
            ("on", "samples loaded from"),
        ] {
            let out = std::process::Command::new(bin)
                .args(["--config", &cfg])
                .env("FUSION_CACHE", cache)
                .env_remove("FUSION_CACHE_DIR")
                .output()
                .unwrap();
            ok(&out);
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(stdout.contains(says), "{says:?} not in {stdout}");
            assert!(!stdout.contains("note:"), "{stdout}");
            files.push(fs::read(run_dir.join(file)).unwrap());
            fs::remove_dir_all(&run_dir).unwrap();
        }
        assert!(data.join(".cache/decoded.safetensors").is_file());
        assert!(
            files[0] == files[1] && files[1] == files[2],
            "{file} differs"
        );
    }
    let run_dir = dir.path().join("run");
    let cfg = write(&dir.path().join("c.toml"), &depth_toml(&data, &run_dir, 1));
    let out = std::process::Command::new(DEPTH)
        .args(["--config", &cfg])
        .env("FUSION_CACHE", "maybe")
        .output()
        .unwrap();
    assert_one_line_error(&out, &["$FUSION_CACHE", "\"maybe\": expected on or off"]);
    assert!(!run_dir.exists());
}

// ---- bad input: one line naming file and field, exit 1, nothing written ----

/// Runs `bin` on config text `toml` and checks the refusal.
fn refused(bin: &str, toml: &str, run_dir: &Path, wanted: &[&str]) -> String {
    let dir = run_dir.parent().unwrap();
    let cfg = write(&dir.join("bad.toml"), toml);
    let out = run(bin, &["--config", &cfg]);
    let line = assert_one_line_error(&out, wanted);
    assert!(!run_dir.exists(), "{} was created", run_dir.display());
    line
}

fn scratch() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir_in(&fixture().root).unwrap();
    let run_dir = dir.path().join("run");
    (dir, run_dir)
}

#[test]
fn unknown_config_key_is_refused() {
    let f = fixture();
    let (_d, run_dir) = scratch();
    let toml = depth_toml(&f.data, &run_dir, 1).replace("[training]\n", "[training]\nepoch = 3\n");
    refused(
        DEPTH,
        &toml,
        &run_dir,
        &["bad.toml line 5", "unknown field `epoch`"],
    );
    let toml = seg_toml(&f.data, &run_dir, 1) + "colour = 1\n";
    refused(SEG, &toml, &run_dir, &["bad.toml line", "colour"]);
}

#[test]
fn out_of_range_setting_names_the_field() {
    let f = fixture();
    let (_d, run_dir) = scratch();
    let toml = depth_toml(&f.data, &run_dir, 1).replace("batch_size = 4", "batch_size = 0");
    refused(DEPTH, &toml, &run_dir, &["bad.toml", "training.batch_size"]);
    let toml = fusion_toml(f, &run_dir, "naive", 1, "") + "[failure]\np_depth_blank = 0.8\n";
    refused(
        FUSION,
        &toml,
        &run_dir,
        &["bad.toml", "failure.p_rgb_fail", "exceeds 1"],
    );
}

#[test]
fn missing_weights_file_is_refused() {
    let f = fixture();
    let (_d, run_dir) = scratch();
    let toml = fusion_toml(f, &run_dir, "conditional", 1, "")
        .replace("runs/seg/seg.safetensors", "runs/seg/nope.safetensors");
    refused(
        FUSION,
        &toml,
        &run_dir,
        &["nope.safetensors", "No such file"],
    );
}

#[test]
fn weights_of_the_wrong_stage_are_refused() {
    let f = fixture();
    let (_d, run_dir) = scratch();
    let seg = f.seg.join("seg.safetensors").display().to_string();
    let depth = f.depth.join("depth.safetensors").display().to_string();
    let swapped = fusion_toml(f, &run_dir, "conditional", 1, "")
        .replace(&seg, "SEG")
        .replace(&depth, &seg)
        .replace("SEG", &depth);
    let line = refused(FUSION, &swapped, &run_dir, &[]);
    assert!(
        line.contains(&format!(
            "{depth}: not a seg-train output (it is a depth-train output): missing tensor encoder.conv1.weight"
        )),
        "{line}"
    );
}

#[test]
fn tensor_of_the_wrong_shape_is_refused() {
    let f = fixture();
    let (_d, run_dir) = scratch();
    let toml = fusion_toml(f, &run_dir, "naive", 1, "") + "[seg.model]\nembedding_dim = 32\n";
    let toml = toml.replace("[head]\n", "[head]\nembedding_dim = 32\n");
    refused(
        FUSION,
        &toml,
        &run_dir,
        &[
            "seg.safetensors",
            "tensor encoder.fc.weight has shape [64, 8192]",
            "expects [32, 8192]",
        ],
    );
}

#[test]
fn dataset_of_the_wrong_image_size_is_refused() {
    let (d, run_dir) = scratch();
    let data = d.path().join("small");
    // A 64x64 dataset: copy the fixture's dataset.json with another camera size.
    let mut spec = fusion_core::data::DatasetSpec::new(
        "test",
        fusion_sim::TagSet::Carla08,
        fusion_sim::CameraSpec {
            width: 64,
            height: 64,
            ..Default::default()
        },
        Weather::ClearNoon,
    );
    spec.seed = None;
    let w = fusion_core::data::DatasetWriter::create(&data, spec).unwrap();
    let mut ep = w.episode("0000").unwrap();
    let frame = fusion_sim::Frame::new(64, 64);
    let pose = fusion_core::data::Pose {
        x: 0.0,
        y: 0.0,
        z: 0.0,
        yaw_deg: 0.0,
    };
    let m = fusion_core::data::Measurement::new(0, 0.0, 0.5, 0.0, 5.0, Weather::ClearNoon, pose);
    ep.write_frame(&frame, &m).unwrap();
    let info = ep.finish().unwrap();
    w.finish(vec![info]).unwrap();
    let toml = depth_toml(&data, &run_dir, 1);
    refused(
        DEPTH,
        &toml,
        &run_dir,
        &[
            "small/dataset.json",
            "field \"camera\"",
            "expected 128x128 images, found 64x64",
        ],
    );
}

#[test]
fn nan_steering_is_refused() {
    let (d, run_dir) = scratch();
    let data = d.path().join("nan");
    write_dataset(&data, Weather::ClearNoon, 2, 3, 9);
    let path = data.join("episodes/0001/measurements.jsonl");
    let text = fs::read_to_string(&path).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let l = &lines[1];
    let start = l.find("\"steer\":").unwrap() + 8;
    let end = start + l[start..].find(',').unwrap();
    lines[1] = format!("{}NaN{}", &l[..start], &l[end..]);
    fs::write(&path, lines.join("\n") + "\n").unwrap();
    refused(
        DEPTH,
        &depth_toml(&data, &run_dir, 1),
        &run_dir,
        &["0001/measurements.jsonl line 2", "field \"steer\"", "NaN"],
    );
}

#[test]
fn existing_run_dir_is_refused_and_resume_without_checkpoint_starts_afresh() {
    let f = fixture();
    let (d, run_dir) = scratch();
    // A finished run's folder is not overwritten.
    let toml = seg_toml(&f.data, &f.seg, 1);
    let cfg = write(&d.path().join("again.toml"), &toml);
    assert_one_line_error(
        &run(SEG, &["--config", &cfg]),
        &["runs/seg", "already exists"],
    );
    let toml = depth_toml(&f.data, &run_dir, 1);
    let cfg = write(&d.path().join("r.toml"), &toml);
    // Nothing to continue: --resume starts the run (docs/reliability.md).
    let out = run(DEPTH, &["--config", &cfg, "--resume"]);
    ok(&out);
    assert!(String::from_utf8_lossy(&out.stdout).contains("starting afresh"));
    assert!(run_dir.join("depth.safetensors").is_file());
}

#[test]
fn shipped_configs_parse_strictly_and_every_key_is_commented() {
    use fusion_core::config::{
        datagen::DatagenConfig, depth::DepthTrainConfig, eval::EvalConfig,
        fusion::FusionTrainConfig, seg::SegTrainConfig,
    };
    let mut n = 0;
    for profile in ["ci", "quick", "paper"] {
        let dir = repo_root().join("configs").join(profile);
        for entry in fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_string_lossy().to_string();
            let loaded = match name.as_str() {
                "seg.toml" => SegTrainConfig::load(&path).map(|_| ()),
                "depth.toml" => DepthTrainConfig::load(&path).map(|_| ()),
                n if n.starts_with("fusion-") => FusionTrainConfig::load(&path).map(|_| ()),
                "datagen.toml" => DatagenConfig::load(&path).map(|_| ()),
                "eval.toml" => EvalConfig::load(&path).map(|_| ()),
                _ => continue,
            };
            loaded.unwrap_or_else(|e| panic!("{e}"));
            let text = fs::read_to_string(&path).unwrap();
            let mut prev_comment = false;
            for (i, line) in text.lines().enumerate() {
                let t = line.trim();
                let is_key = !t.is_empty() && !t.starts_with('#') && !t.starts_with('[');
                if is_key {
                    assert!(
                        t.contains('#') || prev_comment,
                        "{} line {}: key without a comment: {t}",
                        path.display(),
                        i + 1
                    );
                }
                prev_comment = t.starts_with('#');
            }
            n += 1;
        }
    }
    // Per profile: datagen, seg, depth, 12 fusion heads, eval.
    assert_eq!(n, 3 * 16);
}

#[test]
fn health_head_stores_its_fit_and_trains_with_corruptions() {
    let f = fixture();
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let run_dir = dir.path().join("run");
    let toml = fusion_toml(f, &run_dir, "health-conditional", 2, "")
        .replace("[head]\n", "[head]\ncertainty = true\ncond_size = 4\n")
        + "[failure]\np_depth_blank = 0.2\np_rgb_fail = 0.2\n[failure.corruptions]\nrgb-fog = 0.1\nrgb-noise = 0.1\ndepth-holes = 0.1\ndepth-frozen = 0.1\n";
    let cfg = write(&dir.path().join("f.toml"), &toml);
    let out = run(FUSION, &["--config", &cfg]);
    ok(&out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    // 24 samples x 2 variants x (2 RGB + 1 depth image kinds), with probes.
    assert!(
        stdout.contains("144 corrupted rows, with probes"),
        "{stdout}"
    );
    assert!(
        stdout.contains("corrupted "),
        "no corrupted validation: {stdout}"
    );
    let file = run_dir.join("fusion.safetensors");
    let names = tensor_list(&file);
    for want in [
        "certainty.fc1.weight [10, 80]",
        "certainty.fc2.weight [1, 10]",
        "conditional.fc1.weight [10, 76]",
        "conditional.fc2.weight [4, 10]",
        "control.fc1.weight [10, 73]",
        "health.appearance.mean [96]",
        "health.appearance.precision [96, 96]",
        "health.depth.mean [5]",
        "health.depth.precision [5, 5]",
        "health.embedding.mean [64]",
        "health.embedding.precision [64, 64]",
        "health.cross.weight [5, 64]",
        "health.cross.bias [5]",
        "health.cross.mean [5]",
        "health.cross.precision [5, 5]",
        "health.signals.mean [7]",
        "health.signals.std [7]",
    ] {
        assert!(names.iter().any(|n| n == want), "{want} not in {names:?}");
    }
    // The fit is the clean training split's: a symmetric precision with a
    // positive diagonal, floored signal std, and no trace of training.
    let p = tensor_values(&file, "health.embedding.precision");
    for a in 0..64 {
        assert!(p[a * 64 + a] > 0.0);
        for b in 0..a {
            assert!((p[a * 64 + b] - p[b * 64 + a]).abs() <= 1e-5 * p[a * 64 + a].abs());
        }
    }
    let std = tensor_values(&file, "health.signals.std");
    assert!(std.iter().all(|&s| s >= 0.05), "{std:?}");
    let m = json(&run_dir.join("metrics.json"));
    assert!(
        m["val"]["metrics"]["laplace_nll_mixture"].is_number(),
        "{m}"
    );
    assert!(m["val"]["metrics"]["huber_corrupted"].is_number(), "{m}");
}

#[test]
fn bad_corruption_settings_are_refused_with_the_field() {
    let f = fixture();
    let (_d, run_dir) = scratch();
    let base = fusion_toml(f, &run_dir, "conditional", 1, "");
    let toml = base.clone() + "[failure.corruptions]\nrgb-rain = 0.1\n";
    refused(FUSION, &toml, &run_dir, &["bad.toml", "rgb-rain"]);
    let toml = base.clone() + "[failure.corruptions]\nrgb-fog = 0.3\ndepth-noise = 0.2\n";
    refused(
        FUSION,
        &toml,
        &run_dir,
        &["bad.toml", "failure.corruptions", "exceeds 1"],
    );
    let toml = base + "[failure]\ncorruption_variants = 0\n";
    refused(
        FUSION,
        &toml,
        &run_dir,
        &["bad.toml", "failure.corruption_variants"],
    );
}

#[test]
fn a_stage_prints_only_through_the_reporter_its_caller_gives() {
    use fusion_core::reporter::{Channel, Reporter};
    use fusion_core::stages::{depth, RunOptions};
    let f = fixture();
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let run_dir = dir.path().join("run");
    let cfg_path = write(
        &dir.path().join("d.toml"),
        &depth_toml(&f.data, &run_dir, 1),
    );
    let reporter = Reporter::capture();
    let opts = RunOptions {
        reporter: reporter.clone(),
        ..Default::default()
    };
    let out = fusion_core::runtime::run_on_pool(|| depth::run(Path::new(&cfg_path), &opts));
    assert!(out.unwrap().weights.is_some());
    // The decoded cache's notes (first use of the fixture) aside: the split
    // line first, an epoch line, the summary and the output last.
    let lines: Vec<String> = reporter
        .captured_text(Channel::Line)
        .into_iter()
        .filter(|l| !l.starts_with("depth  note: "))
        .collect();
    let n = lines.len();
    assert!(n >= 4, "{lines:#?}");
    assert!(
        lines[0].starts_with("depth ") && lines[0].contains("validation (episodes "),
        "{lines:#?}"
    );
    assert!(
        lines.iter().any(|l| l.starts_with("depth  epoch   1/1")),
        "{lines:#?}"
    );
    assert!(
        lines[n - 2].starts_with("depth  best epoch 1"),
        "{lines:#?}"
    );
    assert_eq!(
        lines[n - 1],
        format!(
            "depth  wrote {}",
            run_dir.join("depth.safetensors").display()
        )
    );
    assert!(reporter.captured_text(Channel::Status).is_empty());
}

// ------------------------------------------------ the health gate and the stored bank (issue 13)

/// A health head config with corruptions; `head` is added to `[head]`.
fn gated_toml(f: &Fixture, run_dir: &Path, mode: &str, head: &str) -> String {
    format!(
        "run_dir = {run_dir:?}\ntrain_data = {:?}\n[seg]\nweights = {:?}\n[depth]\nweights = {:?}\n\
         [head]\nmode = {mode:?}\ncond_size = 4\n{head}\n\
         [training]\nepochs = 2\nbatch_size = 4\nval_fraction = 0.34\npatience = 0\n\
         [failure]\np_depth_blank = 0.2\np_rgb_fail = 0.2\n[failure.corruptions]\nrgb-dark = 0.1\ndepth-holes = 0.1\n",
        f.data,
        f.seg.join("seg.safetensors"),
        f.depth.join("depth.safetensors")
    )
}

/// The (depth, RGB) fractions of clean `split` rows the gate fires on, from
/// fusion-train's gate log line.
fn clean_rows_gated(log: &str, split: &str) -> Vec<f64> {
    let rates = log
        .split("clean rows gated (depth, RGB): ")
        .nth(1)
        .and_then(|rest| rest.split("; fires on").next())
        .unwrap_or_else(|| panic!("no clean gate rates in {log}"));
    let part = rates
        .split("; ")
        .find_map(|p| p.strip_prefix(&format!("{split} ")))
        .unwrap_or_else(|| panic!("no {split} rates in {rates}"));
    part.split(", ")
        .map(|r| r.trim().parse().unwrap_or_else(|_| panic!("{part}")))
        .collect()
}

#[test]
fn a_gated_head_stores_its_gate_and_a_second_seed_reads_the_stored_bank() {
    let f = fixture();
    // Files younger than the caches' racy window are never cached.
    std::thread::sleep(std::time::Duration::from_millis(2100));
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let cache = dir.path().join("cache");
    let toml = gated_toml(
        f,
        &dir.path().join("run"),
        "health-conditional",
        "gate_false_alarm = 0.1",
    );
    let cfg = write(&dir.path().join("gate.toml"), &toml);
    let train = |seed: &str| {
        let out = std::process::Command::new(FUSION)
            .args(["--config", &cfg, "--seed", seed])
            .env("FUSION_CACHE_DIR", &cache)
            .output()
            .unwrap();
        ok(&out);
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let first = train("1");
    assert!(first.contains("computed, stored in"), "{first}");
    assert!(
        first.contains(
            "health gate at false-alarm budget 0.1 on the validation rows: thresholds depth"
        ),
        "{first}"
    );
    // The thresholds come from the clean validation rows, so at most the
    // budget of those rows is gated, per sensor.
    let validation = clean_rows_gated(&first, "validation");
    assert_eq!(validation.len(), 2, "{first}");
    for rate in validation {
        assert!((0.0..=0.1).contains(&rate), "{rate} in {first}");
    }
    assert!(first.contains("rgb-dark#0 "), "{first}");
    let second = train("2");
    assert!(second.contains("; read from "), "{second}");
    // One bank file beside the decoded cache.
    let banks: Vec<_> = fs::read_dir(&cache)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.contains("-bank-") && name.ends_with(".safetensors")
        })
        .collect();
    assert_eq!(banks.len(), 1);
    for seed in ["seed-1", "seed-2"] {
        let file = dir.path().join("run").join(seed).join("fusion.safetensors");
        for (name, len) in [
            ("health.gate.depth.threshold", 1),
            ("health.gate.rgb.threshold", 1),
            ("health.gate.depth.blank_features", 5),
            ("health.gate.depth.blank_probes", 2),
            ("health.gate.rgb.blank_embedding", 64),
            ("health.gate.rgb.blank_probes", 97),
            ("health.gate.depth.median", 1),
            ("health.gate.rgb.median", 1),
            ("health.appearance.mean", 96),
            ("health.appearance.precision", 96 * 96),
        ] {
            let v = tensor_values(&file, name);
            assert_eq!(v.len(), len, "{name}");
            assert!(
                v.iter().all(|x| x.is_finite() && x.abs() < 1e30),
                "{name} {v:?}"
            );
        }
        // The depth-net fallback (the default) is the depth net's own control.
        for layer in ["fc1.weight", "fc1.bias", "fc2.weight", "fc2.bias"] {
            assert_eq!(
                tensor_values(&file, &format!("health.gate.fallback.{layer}")),
                tensor_values(
                    &f.depth.join("depth.safetensors"),
                    &format!("control.{layer}")
                ),
                "{layer}"
            );
        }
        // The clean median lies below the threshold it scales.
        for sensor in ["depth", "rgb"] {
            let t = tensor_values(&file, &format!("health.gate.{sensor}.threshold"))[0];
            let m = tensor_values(&file, &format!("health.gate.{sensor}.median"))[0];
            assert!(m < t, "{sensor}: median {m}, threshold {t}");
        }
        // A blank depth map has every pixel invalid.
        assert_eq!(
            tensor_values(&file, "health.gate.depth.blank_probes")[0],
            1.0
        );
    }
    // Both seeds saw the same bank: the same blank embedding and thresholds.
    let a = dir.path().join("run/seed-1/fusion.safetensors");
    let b = dir.path().join("run/seed-2/fusion.safetensors");
    for name in [
        "health.gate.rgb.blank_embedding",
        "health.gate.rgb.threshold",
    ] {
        assert_eq!(tensor_values(&a, name), tensor_values(&b, name), "{name}");
    }
}

#[test]
fn the_path_blend_is_fitted_after_training_and_changes_no_trained_weight() {
    let f = fixture();
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let cache = dir.path().join("cache");
    let train = |name: &str, head: &str| {
        let run = dir.path().join(name);
        let toml = gated_toml(f, &run, "health-conditional", head);
        let cfg = write(&dir.path().join(format!("{name}.toml")), &toml);
        let out = std::process::Command::new(FUSION)
            .args(["--config", &cfg])
            .env("FUSION_CACHE_DIR", &cache)
            .output()
            .unwrap();
        ok(&out);
        (run, String::from_utf8_lossy(&out.stdout).into_owned())
    };
    let (plain, plain_log) = train("plain", "gate_false_alarm = 0.1");
    assert!(!plain_log.contains("path blend"), "{plain_log}");
    let (blended, log) = train(
        "blended",
        "gate_false_alarm = 0.1\npath_blend = \"validation\"",
    );
    let w: f32 = log
        .split("path blend on the validation rows: fused weight ")
        .nth(1)
        .and_then(|rest| rest.split(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no path blend line in {log}"));
    let file = blended.join("fusion.safetensors");
    let stored = tensor_values(&file, "health.gate.fused_weight");
    assert_eq!(stored.len(), 1);
    // A point of the grid (steps of 0.05), as logged and in metrics.json.
    let steps = stored[0] * 20.0;
    assert!((steps - steps.round()).abs() < 1e-4, "{stored:?}");
    assert!((stored[0] - w).abs() < 0.005, "{stored:?} vs {w}");
    let m = json(&blended.join("metrics.json"));
    assert_eq!(
        m["path_blend_fused_weight"].as_f64(),
        Some(f64::from(stored[0]))
    );
    // Fitted after training: every other tensor is the plain head's.
    let names = tensor_list(&file);
    let plain_file = plain.join("fusion.safetensors");
    let mut others = tensor_list(&plain_file);
    others.push("health.gate.fused_weight [1]".into());
    others.sort();
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(sorted, others);
    for entry in &names {
        // "name [dims]"
        let name = entry.split(' ').next().unwrap();
        if name == "health.gate.fused_weight" {
            continue;
        }
        assert_eq!(
            tensor_values(&file, name),
            tensor_values(&plain_file, name),
            "{name}"
        );
    }
}

/// Regression: a head without health signals that builds the shared bank
/// first used to store the seg entropy of an untrained decoder, and a
/// health head reading that bank trained on noise (and on different noise
/// each fresh cache). Now the bank is the same whoever builds it.
#[test]
fn a_health_head_gets_the_same_weights_whichever_head_built_the_bank() {
    let f = fixture();
    std::thread::sleep(std::time::Duration::from_millis(2100));
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let train = |mode: &str, run: &str, cache: &str| {
        let toml = gated_toml(f, &dir.path().join(run), mode, "");
        let cfg = write(&dir.path().join(format!("{run}.toml")), &toml);
        let out = std::process::Command::new(FUSION)
            .args(["--config", &cfg, "--seed", "1"])
            .env("FUSION_CACHE_DIR", dir.path().join(cache))
            .output()
            .unwrap();
        ok(&out);
        dir.path().join(run).join("seed-1/fusion.safetensors")
    };
    let alone = train("health-conditional", "alone", "cache-a");
    train("conditional", "first", "cache-b");
    let after = train("health-conditional", "after", "cache-b");
    assert_eq!(common::tensors(&alone), common::tensors(&after));
}

/// `fusion-train --prepare` (the pipeline's step before the heads fan out)
/// stores the bank on several threads and trains nothing; a head then
/// reads that bank (and no pixels) and trains the same weights as a head
/// that built its bank itself on one thread.
#[test]
fn a_prepared_bank_is_read_by_the_head_and_gives_the_same_weights() {
    let f = fixture();
    std::thread::sleep(std::time::Duration::from_millis(2100));
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let cfg_of = |run: &str| {
        let toml = gated_toml(f, &dir.path().join(run), "health-conditional", "");
        write(&dir.path().join(format!("{run}.toml")), &toml)
    };
    let fusion = |args: &[&str], cache: &str, threads: &str| {
        let out = std::process::Command::new(FUSION)
            .args(args)
            .env("FUSION_CACHE_DIR", dir.path().join(cache))
            .env("RAYON_NUM_THREADS", threads)
            .output()
            .unwrap();
        ok(&out);
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let alone = cfg_of("alone");
    let log = fusion(&["--config", &alone, "--seed", "1"], "cache-a", "1");
    assert!(log.contains("computed, stored in"), "{log}");
    let (prepared, other) = (cfg_of("prepared"), cfg_of("other"));
    let log = fusion(
        &["--config", &prepared, "--prepare", &other],
        "cache-b",
        "2",
    );
    assert!(log.contains("computed, stored in"), "{log}");
    assert!(log.contains("read from"), "{log}");
    assert!(!dir.path().join("prepared").exists());
    assert!(!dir.path().join("other").exists());
    let log = fusion(&["--config", &prepared, "--seed", "1"], "cache-b", "1");
    assert!(log.contains("read from"), "{log}");
    assert!(log.contains("pixels not read"), "{log}");
    let weights = |run: &str| dir.path().join(run).join("seed-1/fusion.safetensors");
    assert_eq!(
        common::tensors(&weights("alone")),
        common::tensors(&weights("prepared"))
    );
}

/// A bank with corruption slots takes its clean and blank rows from the
/// stored bank without slots (`fusion-train --prepare` builds that one
/// first in the pipeline) and is the same file, byte for byte, as the bank
/// built from scratch.
#[test]
fn a_corrupted_bank_takes_the_clean_banks_rows_and_is_the_same_file() {
    let f = fixture();
    std::thread::sleep(std::time::Duration::from_millis(2100));
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let gated = write(
        &dir.path().join("gated.toml"),
        &gated_toml(f, &dir.path().join("g"), "health-conditional", ""),
    );
    let clean_toml = gated_toml(f, &dir.path().join("c"), "conditional", "").replace(
        "[failure.corruptions]\nrgb-dark = 0.1\ndepth-holes = 0.1\n",
        "",
    );
    assert!(!clean_toml.contains("corruptions"));
    let clean = write(&dir.path().join("clean.toml"), &clean_toml);
    let prepare = |cfgs: &[&str], cache: &str| {
        let mut args = vec!["--config", cfgs[0], "--prepare"];
        args.extend(&cfgs[1..]);
        let out = std::process::Command::new(FUSION)
            .args(&args)
            .env("FUSION_CACHE_DIR", dir.path().join(cache))
            .output()
            .unwrap();
        ok(&out);
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let log = prepare(&[&clean, &gated], "cache-a");
    assert!(log.contains("note: clean rows taken from"), "{log}");
    let log = prepare(&[&gated], "cache-b");
    assert!(!log.contains("clean rows taken from"), "{log}");
    let banks = |cache: &str| -> Vec<std::path::PathBuf> {
        let mut v: Vec<_> = fs::read_dir(dir.path().join(cache))
            .unwrap()
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                let name = p.file_name().unwrap().to_string_lossy().into_owned();
                name.contains("-bank-") && name.ends_with(".safetensors")
            })
            .collect();
        v.sort();
        v
    };
    let (a, b) = (banks("cache-a"), banks("cache-b"));
    assert_eq!((a.len(), b.len()), (2, 1));
    let same = a
        .iter()
        .find(|p| p.file_name() == b[0].file_name())
        .expect("the corrupted bank in both caches");
    assert!(fs::read(same).unwrap() == fs::read(&b[0]).unwrap());
}

#[test]
fn bad_gate_settings_are_refused_with_the_field() {
    let f = fixture();
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let run_dir = dir.path().join("run");
    for (mode, head, wanted) in [
        ("health-conditional", "gate_false_alarm = 0.7", "(0, 0.5]"),
        ("health-conditional", "gate_false_alarm = 0.0", "(0, 0.5]"),
        (
            "conditional",
            "gate_false_alarm = 0.01",
            "health-conditional",
        ),
    ] {
        let cfg = write(
            &dir.path().join("bad.toml"),
            &gated_toml(f, &run_dir, mode, head),
        );
        let out = run(FUSION, &["--config", &cfg]);
        assert_one_line_error(&out, &["bad.toml", "head.gate_false_alarm", wanted]);
        assert!(!run_dir.exists());
    }
    for (head, wanted) in [
        ("gate_fallback = \"head\"", "gate_false_alarm"),
        (
            "gate_false_alarm = 0.01\ncontrol_hidden = 7",
            "control_hidden is 7",
        ),
    ] {
        let cfg = write(
            &dir.path().join("bad.toml"),
            &gated_toml(f, &run_dir, "health-conditional", head),
        );
        let out = run(FUSION, &["--config", &cfg]);
        assert_one_line_error(&out, &["bad.toml", "head.gate_fallback", wanted]);
        assert!(!run_dir.exists());
    }
}

#[test]
fn a_gated_head_file_without_a_gate_tensor_is_refused_naming_it() {
    let f = fixture();
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let run_dir = dir.path().join("run");
    let cfg = write(
        &dir.path().join("gate.toml"),
        &gated_toml(f, &run_dir, "health-conditional", "gate_false_alarm = 0.05"),
    );
    ok(&run(FUSION, &["--config", &cfg]));
    let head = run_dir.join("fusion.safetensors");
    let bytes = fs::read(&head).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    for cut_name in [
        "health.appearance.mean",
        "health.appearance.precision",
        "health.gate.rgb.threshold",
        "health.gate.rgb.median",
        "health.gate.depth.median",
        "health.gate.depth.blank_features",
        "health.gate.fallback.fc1.weight",
        "health.gate.fallback.fc2.bias",
    ] {
        let kept: Vec<(String, safetensors::tensor::TensorView<'_>)> = st
            .tensors()
            .into_iter()
            .filter(|(n, _)| n != cut_name)
            .collect();
        let cut = dir.path().join("cut.safetensors");
        safetensors::serialize_to_file(kept, meta.metadata().clone(), &cut).unwrap();
        let err = match fusion_core::eval::artifacts::read_head(&cut) {
            Ok(_) => panic!("{cut_name} cut, but the head loaded"),
            Err(e) => e.to_string(),
        };
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(
            err.contains("cut.safetensors") && err.contains(cut_name),
            "{err}"
        );
    }
}
