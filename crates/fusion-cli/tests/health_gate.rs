//! The health gate and the stored sensor bank of issue 13, through
//! fusion-train on a tiny simulated dataset: a gated health head stores its
//! thresholds and blank inputs, a second seed reads the bank the first one
//! stored, and every bad gate setting or a head file without its gate is
//! refused in one line naming the file and the field or tensor.

mod common;

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{assert_one_line_error, repo_root, run, write, write_dataset};
use fusion_sim::Weather;

const SEG: &str = env!("CARGO_BIN_EXE_seg-train");
const DEPTH: &str = env!("CARGO_BIN_EXE_depth-train");
const FUSION: &str = env!("CARGO_BIN_EXE_fusion-train");

struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
    data: PathBuf,
    seg: PathBuf,
    depth: PathBuf,
}

fn ok(out: &std::process::Output) -> String {
    assert!(
        out.status.success(),
        "stdout: {}\nstderr: {}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        let data = root.join("train");
        write_dataset(&data, Weather::ClearNoon, 3, 8, 7);
        // Files younger than the caches' racy window are never cached.
        std::thread::sleep(std::time::Duration::from_millis(2100));
        let labels = repo_root().join("configs/labels/carla-0.8.toml");
        let seg = root.join("runs/seg");
        let cfg = write(
            &root.join("seg.toml"),
            &format!(
                "run_dir = {seg:?}\ntrain_data = {data:?}\nlabels = {labels:?}\n[training]\nepochs = 1\nbatch_size = 8\nval_fraction = 0.34\n"
            ),
        );
        ok(&run(SEG, &["--config", &cfg]));
        let depth = root.join("runs/depth");
        let cfg = write(
            &root.join("depth.toml"),
            &format!(
                "run_dir = {depth:?}\ntrain_data = {data:?}\nmax_depth_m = 50.0\n[training]\nepochs = 1\nbatch_size = 4\nval_fraction = 0.34\npatience = 0\n"
            ),
        );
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

/// A health head config with corruptions; `head` is added to `[head]`.
fn health_toml(f: &Fixture, run_dir: &Path, mode: &str, head: &str) -> String {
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

fn tensor(path: &Path, name: &str) -> Vec<f32> {
    let bytes = fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st
        .tensor(name)
        .unwrap_or_else(|_| panic!("{name} not in the file"));
    t.data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[test]
fn a_gated_head_stores_its_gate_and_a_second_seed_reads_the_stored_bank() {
    let f = fixture();
    let dir = tempfile::tempdir_in(&f.root).unwrap();
    let cache = dir.path().join("cache");
    let toml = health_toml(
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
        ok(&out)
    };
    let first = train("1");
    assert!(first.contains("computed, stored in"), "{first}");
    assert!(
        first.contains("health gate at false-alarm budget 0.1: thresholds depth"),
        "{first}"
    );
    assert!(first.contains("rgb-dark#0 "), "{first}");
    let second = train("2");
    assert!(second.contains("; read from "), "{second}");
    // One bank file beside the decoded cache.
    let banks: Vec<_> = fs::read_dir(&cache)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains("-bank-"))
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
            ("health.gate.rgb.blank_probes", 1),
        ] {
            let v = tensor(&file, name);
            assert_eq!(v.len(), len, "{name}");
            assert!(
                v.iter().all(|x| x.is_finite() && x.abs() < 1e30),
                "{name} {v:?}"
            );
        }
        // A blank depth map has every pixel invalid.
        assert_eq!(tensor(&file, "health.gate.depth.blank_probes")[0], 1.0);
    }
    // Both seeds saw the same bank: the same blank embedding and thresholds.
    let a = dir.path().join("run/seed-1/fusion.safetensors");
    let b = dir.path().join("run/seed-2/fusion.safetensors");
    for name in [
        "health.gate.rgb.blank_embedding",
        "health.gate.rgb.threshold",
    ] {
        assert_eq!(tensor(&a, name), tensor(&b, name), "{name}");
    }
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
            &health_toml(f, &run_dir, mode, head),
        );
        let out = run(FUSION, &["--config", &cfg]);
        assert_one_line_error(&out, &["bad.toml", "head.gate_false_alarm", wanted]);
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
        &health_toml(f, &run_dir, "health-conditional", "gate_false_alarm = 0.05"),
    );
    ok(&run(FUSION, &["--config", &cfg]));
    let head = run_dir.join("fusion.safetensors");
    let bytes = fs::read(&head).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    for cut_name in [
        "health.gate.rgb.threshold",
        "health.gate.depth.blank_features",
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
