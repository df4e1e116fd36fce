//! The bad-input suite: what a careless user, a broken recorder or a dying
//! machine can hand the stage binaries. Every case asserts exit code 1, one
//! stderr line naming the file and the field (or tensor), no panic, and no
//! partial or blocking output: a refused run leaves no folder, and a killed
//! or failed one is continued by the documented command (`--resume`) to the
//! bytes an uninterrupted run gives. docs/reliability.md lists the cases.
//!
//! Cost: one tiny dataset (3 x 6 frames) and test set (2 x 6), producers
//! and a head trained once for 1-3 epochs; most cases stop before any
//! training. About 30 s of CI on 2 cores.

mod common;

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use common::ci_runs::copy_dir;
use common::{repo_root, tensors, write, write_dataset};
use fusion_sim::Weather;

const SEG: &str = env!("CARGO_BIN_EXE_seg-train");
const DEPTH: &str = env!("CARGO_BIN_EXE_depth-train");
const FUSION: &str = env!("CARGO_BIN_EXE_fusion-train");
const EVAL: &str = env!("CARGO_BIN_EXE_evaluate");
const DATAGEN: &str = env!("CARGO_BIN_EXE_datagen");

/// Data, producers and a head shared by every case.
struct Base {
    _dir: tempfile::TempDir,
    root: PathBuf,
    train: PathBuf,
    test: PathBuf,
    seg: PathBuf,
    depth: PathBuf,
    head: PathBuf,
    /// depth.safetensors of an uninterrupted 3-epoch depth run of `depth_toml`.
    depth_reference: Vec<(String, Vec<u8>)>,
}

fn labels() -> String {
    repo_root()
        .join("configs/labels/carla-0.8.toml")
        .display()
        .to_string()
}

fn seg_toml(data: &Path, run_dir: &Path) -> String {
    format!(
        "run_dir = {run_dir:?}\ntrain_data = {data:?}\nlabels = {:?}\n\
         [training]\nepochs = 1\nbatch_size = 8\nval_fraction = 0.34\n",
        labels()
    )
}

fn depth_toml(data: &Path, run_dir: &Path) -> String {
    format!(
        "run_dir = {run_dir:?}\ntrain_data = {data:?}\nmax_depth_m = 50.0\n\
         [training] # comment after a header\nepochs = 3\nbatch_size = 4\nval_fraction = 0.34\npatience = 0\n\
         [optimiser] # AdamW\nlr = 0.003\n"
    )
}

fn fusion_toml(b: &Base, run_dir: &Path, seg: &Path, depth: &Path) -> String {
    format!(
        "run_dir = {run_dir:?}\ntrain_data = {:?}\n[seg]\nweights = {seg:?}\n[depth]\nweights = {depth:?}\n\
         [head] # the paper's head\nmode = \"conditional\"\n\
         [training]\nepochs = 1\nbatch_size = 4\nval_fraction = 0.34\npatience = 0\n",
        b.train
    )
}

fn eval_toml(b: &Base, run_dir: &Path, head: &Path) -> String {
    format!(
        "run_dir = {run_dir:?}\ntrain_data = {:?}\ntest_data = [{:?}]\nlabels = {:?}\n\
         main_model = \"conditional, blank RGB\"\nreconstruction_samples = 1\n\
         [[models]]\nname = \"conditional, blank RGB\"\nmode = \"conditional\"\nweights = [{head:?}]\n\
         [closed_loop]\nenabled = false\n",
        b.train,
        b.test,
        labels()
    )
}

fn ok(out: &Output) {
    assert!(
        out.status.success(),
        "stdout: {}\nstderr: {}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn run_env(bin: &str, args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(bin);
    c.args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("run the stage binary")
}

fn run(bin: &str, args: &[&str]) -> Output {
    run_env(bin, args, &[])
}

fn base() -> &'static Base {
    static B: OnceLock<Base> = OnceLock::new();
    B.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        let train = root.join("train");
        let test = root.join("test");
        write_dataset(&train, Weather::ClearNoon, 3, 6, 11);
        write_dataset(&test, Weather::ClearNoon, 2, 6, 12);
        let seg = root.join("runs/seg");
        let cfg = write(&root.join("seg.toml"), &seg_toml(&train, &seg));
        ok(&run(SEG, &["--config", &cfg]));
        let depth = root.join("runs/depth");
        let cfg = write(&root.join("depth.toml"), &depth_toml(&train, &depth));
        ok(&run(DEPTH, &["--config", &cfg]));
        let depth_reference = tensors(&depth.join("depth.safetensors"));
        let mut b = Base {
            _dir: dir,
            root: root.clone(),
            train,
            test,
            seg: seg.join("seg.safetensors"),
            depth: depth.join("depth.safetensors"),
            head: PathBuf::new(),
            depth_reference,
        };
        let fusion = root.join("runs/fusion");
        let cfg = write(
            &root.join("fusion.toml"),
            &fusion_toml(&b, &fusion, &b.seg, &b.depth),
        );
        ok(&run(FUSION, &["--config", &cfg]));
        b.head = fusion.join("fusion.safetensors");
        b
    })
}

/// A fresh folder for one case, inside the shared root.
fn scratch() -> tempfile::TempDir {
    tempfile::tempdir_in(&base().root).unwrap()
}

/// Exit code 1, one stderr line that starts with `error: ` and holds every
/// string of `wanted`, no panic. Returns the line.
fn refused(out: &Output, wanted: &[&str]) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(out.status.code(), Some(1), "stderr: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "one line expected, got: {stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    for w in wanted {
        assert!(lines[0].contains(w), "{w:?} not in: {stderr}");
    }
    lines[0].to_string()
}

/// Runs `bin --config <dir>/bad.toml` with `toml`; refused as in
/// [`refused`], and `run_dir` was not created.
fn refused_config(bin: &str, toml: &str, run_dir: &Path, wanted: &[&str]) -> String {
    let dir = run_dir.parent().unwrap();
    let cfg = write(&dir.join("bad.toml"), toml);
    let line = refused(&run(bin, &["--config", &cfg]), wanted);
    assert!(!run_dir.exists(), "{} was created", run_dir.display());
    line
}

/// The stage whose valid config a config case edits.
#[derive(Clone, Copy)]
enum Stage {
    Seg,
    Depth,
    Fusion,
    Eval,
}

/// Runs `stage` on `edit` of its valid config (written to `bad.toml` in a
/// scratch folder): refused as in [`refused_config`]. Returns the line.
fn refused_edit(stage: Stage, edit: impl FnOnce(String) -> String, wanted: &[&str]) -> String {
    let b = base();
    let d = scratch();
    let run_dir = d.path().join("run");
    let (bin, toml) = match stage {
        Stage::Seg => (SEG, seg_toml(&b.train, &run_dir)),
        Stage::Depth => (DEPTH, depth_toml(&b.train, &run_dir)),
        Stage::Fusion => (FUSION, fusion_toml(b, &run_dir, &b.seg, &b.depth)),
        Stage::Eval => (EVAL, eval_toml(b, &run_dir, &b.head)),
    };
    refused_config(bin, &edit(toml), &run_dir, wanted)
}

/// A copy of the training set in `dir` (without its decoded cache).
fn train_copy(dir: &Path) -> PathBuf {
    let d = dir.join("train");
    copy_dir(&base().train, &d);
    d
}

/// `*.tmp` files anywhere under `dir`.
fn tmp_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(rd) = fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(tmp_files(&p));
            } else if p.to_string_lossy().ends_with(".tmp") {
                out.push(p);
            }
        }
    }
    out
}

// ---------------------------------------------------------------- configs

#[test]
fn config_comment_after_table_header_keeps_the_field_path() {
    let line = refused_edit(
        Stage::Depth,
        |t| t.replace("lr = 0.003", "lr = \"fast\""),
        &["bad.toml line 10", "field \"optimiser.lr\""],
    );
    assert!(!line.contains('#'), "{line}");
}

#[test]
fn config_lr_infinite_as_f32() {
    refused_edit(
        Stage::Depth,
        |t| t.replace("lr = 0.003", "lr = 1e300"),
        &["bad.toml line 10", "\"optimiser.lr\"", "f32"],
    );
}

#[test]
fn config_eps_zero_as_f32() {
    refused_edit(
        Stage::Depth,
        |t| t.replace("lr = 0.003", "lr = 0.003\neps = 1e-50"),
        &["bad.toml line 11", "\"optimiser.eps\""],
    );
}

#[test]
fn config_zero_filters() {
    refused_edit(
        Stage::Depth,
        |t| t + "[model]\nfilters = [0, 5, 5]\n",
        &["bad.toml", "\"model.filters[0]\"", "at least 1"],
    );
}

#[test]
fn config_zero_batch_size() {
    refused_edit(
        Stage::Depth,
        |t| t.replace("batch_size = 4", "batch_size = 0"),
        &["bad.toml line 6", "\"training.batch_size\""],
    );
}

#[test]
fn config_huge_batch_size() {
    refused_edit(
        Stage::Depth,
        |t| t.replace("batch_size = 4", "batch_size = 100000000"),
        &["bad.toml line 6", "\"training.batch_size\""],
    );
}

#[test]
fn config_absurd_embedding_dim_is_an_error_not_an_abort() {
    refused_edit(
        Stage::Seg,
        |t| t + "[model]\nembedding_dim = 4000000000\n",
        &["bad.toml line 9", "\"model.embedding_dim\""],
    );
}

#[test]
fn config_empty_channel_list() {
    refused_edit(
        Stage::Seg,
        |t| t + "[model]\nchannels = []\n",
        &["bad.toml line 9", "\"model.channels\""],
    );
}

#[test]
fn config_class_weights_of_the_wrong_length() {
    refused_edit(
        Stage::Seg,
        |t| t.replace("[training]", "class_weights = [1.0, 2.0]\n[training]"),
        &["bad.toml line 4", "\"class_weights\""],
    );
}

#[test]
fn config_missing_required_key() {
    let b = base();
    let d = scratch();
    let run_dir = d.path().join("run");
    let toml = seg_toml(&b.train, &run_dir).replace("run_dir", "# run_dir");
    let cfg = write(&d.path().join("bad.toml"), &toml);
    refused(
        &run(SEG, &["--config", &cfg]),
        &["bad.toml", "\"run_dir\"", "missing field"],
    );
}

#[test]
fn config_zero_cond_size() {
    refused_edit(
        Stage::Fusion,
        |t| {
            t.replace(
                "mode = \"conditional\"",
                "mode = \"conditional\"\ncond_size = 0",
            )
        },
        &["bad.toml line 9", "\"head.cond_size\""],
    );
}

#[test]
fn config_absurd_head_width() {
    refused_edit(
        Stage::Fusion,
        |t| {
            t.replace(
                "mode = \"conditional\"",
                "mode = \"conditional\"\ncond_hidden = 3000000000",
            )
        },
        &["bad.toml line 9", "\"head.cond_hidden\""],
    );
}

#[test]
fn config_probability_above_one() {
    refused_edit(
        Stage::Fusion,
        |t| t + "[failure]\np_rgb_fail = 2.0\n",
        &["bad.toml line 15", "\"failure.p_rgb_fail\""],
    );
}

#[test]
fn config_zero_drive_steps() {
    refused_edit(
        Stage::Eval,
        |t| {
            t.replace(
                "enabled = false",
                "enabled = true\n[closed_loop.drive]\nmax_steps = 0",
            )
        },
        &["bad.toml line 14", "\"closed_loop.drive.max_steps\""],
    );
}

#[test]
fn config_unknown_sensor_configuration() {
    refused_edit(
        Stage::Eval,
        |t| t.replace("main_model", "sensors = [\"both\", \"lidar\"]\nmain_model"),
        &["bad.toml line 5", "\"sensors[1]\"", "lidar"],
    );
}

#[test]
fn config_main_model_not_listed() {
    refused_edit(
        Stage::Eval,
        |t| {
            t.replace(
                "main_model = \"conditional, blank RGB\"",
                "main_model = \"nope\"",
            )
        },
        &["bad.toml line 5", "\"main_model\""],
    );
}

#[test]
fn config_absurd_camera_size() {
    let d = scratch();
    let out_dir = d.path().join("data");
    let toml = format!(
        "seed = 1\noutput = {out_dir:?}\n[train]\nweather = \"ClearNoon\"\nepisodes = 1\nframes_per_episode = 2\n\
         [test]\nweathers = [\"ClearNoon\"]\nepisodes = 1\nframes_per_episode = 2\n\
         [sim.camera] # the camera\nwidth = 100000\nheight = 128\nfov_deg = 90.0\n\
         [sim.camera.mount]\nx = 2.0\ny = 0.0\nz = 1.4\npitch_deg = -15.0\nyaw_deg = 0.0\nroll_deg = 0.0\n"
    );
    refused_config(
        DATAGEN,
        &toml,
        &out_dir,
        &["bad.toml line 12", "\"sim.camera.width\""],
    );
}

#[test]
fn config_not_utf8() {
    let d = scratch();
    let cfg = d.path().join("bad.toml");
    fs::write(&cfg, b"run_dir = \"\xff\xfe\"\n").unwrap();
    refused(
        &run(DEPTH, &["--config", cfg.to_str().unwrap()]),
        &["bad.toml"],
    );
}

#[test]
fn config_that_is_not_a_config_file() {
    let d = scratch();
    let cfg = d.path().join("huge.toml");
    fs::write(&cfg, vec![b'#'; 3 << 20]).unwrap();
    refused(
        &run(DEPTH, &["--config", cfg.to_str().unwrap()]),
        &["huge.toml", "not a config file"],
    );
}

#[test]
fn config_syntax_error() {
    refused_edit(
        Stage::Depth,
        |t| t.replace("[optimiser]", "[optimiser"),
        &["bad.toml line 9"],
    );
}

#[test]
fn label_table_with_a_tag_twice() {
    let b = base();
    let d = scratch();
    let run_dir = d.path().join("run");
    let table = fs::read_to_string(labels())
        .unwrap()
        .replacen("tags = [6]", "tags = [6, 7]", 1);
    let lt = write(&d.path().join("labels.toml"), &table);
    let toml = seg_toml(&b.train, &run_dir).replace(&labels(), &lt);
    refused_config(
        SEG,
        &toml,
        &run_dir,
        &["labels.toml line", "\"class[1].tags[1]\"", "assigned twice"],
    );
}

#[test]
fn negative_seed_gets_a_clear_message() {
    let b = base();
    let d = scratch();
    let run_dir = d.path().join("run");
    let cfg = write(
        &d.path().join("f.toml"),
        &fusion_toml(b, &run_dir, &b.seg, &b.depth),
    );
    let out = run(FUSION, &["--config", &cfg, "--seed", "-1"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    // A usage error: clap's exit code 2, its message plus a hint line.
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("--seed") && stderr.contains("whole number"),
        "{stderr}"
    );
    assert!(!run_dir.exists());
}

// ---------------------------------------------------------------- datasets

/// Writes an 8-bit palette PNG of the camera size over `path`.
fn write_palette_png(path: &Path) {
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, 128, 128);
        enc.set_color(png::ColorType::Indexed);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_palette(vec![128u8, 64, 128, 70, 70, 70]);
        let mut w = enc.write_header().unwrap();
        w.write_image_data(&vec![0u8; 128 * 128]).unwrap();
        w.finish().unwrap();
    }
    fs::write(path, bytes).unwrap();
}

fn depth_on(data: &Path, dir: &Path, env: &[(&str, &str)], wanted: &[&str]) {
    let run_dir = dir.join("run");
    let cfg = write(&dir.join("d.toml"), &depth_toml(data, &run_dir));
    refused(&run_env(DEPTH, &["--config", &cfg], env), wanted);
    assert!(!run_dir.exists());
}

#[test]
fn dataset_palette_semantic_png() {
    let d = scratch();
    let data = train_copy(d.path());
    write_palette_png(&data.join("episodes/0001/semantic/000003.png"));
    let run_dir = d.path().join("run");
    let cfg = write(&d.path().join("s.toml"), &seg_toml(&data, &run_dir));
    refused(
        &run(SEG, &["--config", &cfg]),
        &["0001/semantic/000003.png", "palette"],
    );
    assert!(!run_dir.exists());
    refused(
        &run(DATAGEN, &["--verify", data.to_str().unwrap()]),
        &["000003.png", "palette"],
    );
}

#[test]
fn dataset_bad_semantic_png_refused_with_the_cache_off() {
    let d = scratch();
    let data = train_copy(d.path());
    write_palette_png(&data.join("episodes/0002/semantic/000001.png"));
    // depth-train never uses the semantic PNGs, and refuses them all the same.
    depth_on(
        &data,
        d.path(),
        &[("FUSION_CACHE", "off")],
        &["0002/semantic/000001.png", "palette"],
    );
    depth_on(
        &data,
        d.path(),
        &[],
        &["0002/semantic/000001.png", "palette"],
    );
}

#[test]
fn dataset_truncated_png() {
    let d = scratch();
    let data = train_copy(d.path());
    let png = data.join("episodes/0000/rgb/000004.png");
    let bytes = fs::read(&png).unwrap();
    fs::write(&png, &bytes[..bytes.len() / 2]).unwrap();
    depth_on(&data, d.path(), &[], &["0000/rgb/000004.png"]);
}

#[test]
fn dataset_png_of_the_wrong_size() {
    let d = scratch();
    let data = train_copy(d.path());
    let png = data.join("episodes/0000/depth/000002.png");
    let small =
        fusion_core::data::codec::encode_png(&vec![0u8; 64 * 64 * 3], 64, 64, &png).unwrap();
    fs::write(&png, small).unwrap();
    depth_on(
        &data,
        d.path(),
        &[],
        &["0000/depth/000002.png", "expected 128x128"],
    );
}

#[test]
fn dataset_missing_png() {
    let d = scratch();
    let data = train_copy(d.path());
    fs::remove_file(data.join("episodes/0001/depth/000005.png")).unwrap();
    depth_on(&data, d.path(), &[], &["0001/depth/000005.png", "missing"]);
}

/// Replaces `from` (which must be there) by `to` in the file `path`.
fn replace_in(path: &Path, from: &str, to: &str) {
    let text = fs::read_to_string(path).unwrap();
    assert!(text.contains(from), "{} holds no {from:?}", path.display());
    fs::write(path, text.replace(from, to)).unwrap();
}

#[test]
fn dataset_json_non_finite_value() {
    let d = scratch();
    let data = train_copy(d.path());
    replace_in(
        &data.join("dataset.json"),
        "\"max_steer_deg\": 70.0",
        "\"max_steer_deg\": NaN",
    );
    depth_on(&data, d.path(), &[], &["dataset.json", "max_steer_deg"]);
}

#[test]
fn dataset_json_frame_count_mismatch() {
    let d = scratch();
    let data = train_copy(d.path());
    replace_in(
        &data.join("dataset.json"),
        "\"frame_count\": 18",
        "\"frame_count\": 19",
    );
    depth_on(&data, d.path(), &[], &["dataset.json", "frame_count"]);
}

#[test]
fn measurements_non_finite_steer() {
    let d = scratch();
    let data = train_copy(d.path());
    let p = data.join("episodes/0001/measurements.jsonl");
    let text = fs::read_to_string(&p).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let at = lines[2].find("\"steer\":").unwrap();
    let end = at + lines[2][at..].find(',').unwrap();
    lines[2].replace_range(at..end, "\"steer\":Infinity");
    fs::write(&p, lines.join("\n") + "\n").unwrap();
    depth_on(
        &data,
        d.path(),
        &[],
        &["measurements.jsonl line 3", "steer"],
    );
}

#[test]
fn measurements_broken_line() {
    let d = scratch();
    let data = train_copy(d.path());
    let p = data.join("episodes/0000/measurements.jsonl");
    let text = fs::read_to_string(&p).unwrap();
    fs::write(&p, text.replacen("}\n", "\n", 1)).unwrap();
    depth_on(&data, d.path(), &[], &["measurements.jsonl line 1"]);
}

#[test]
fn dataset_without_dataset_json() {
    let d = scratch();
    let data = train_copy(d.path());
    fs::remove_file(data.join("dataset.json")).unwrap();
    depth_on(&data, d.path(), &[], &["train", "no dataset.json"]);
}

// ---------------------------------------------------------------- weights

/// Copies the safetensors file `src` to `dst`, `edit` changing the f32
/// values of each tensor; `extra` tensors are added.
fn edit_weights(
    src: &Path,
    dst: &Path,
    edit: impl Fn(&str, &mut [f32]),
    extra: &[(&str, Vec<f32>)],
) {
    let bytes = fs::read(src).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, view) in st.tensors() {
        let mut v: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        edit(&name, &mut v);
        tensors.push((
            name,
            view.shape().to_vec(),
            v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ));
    }
    for (name, v) in extra {
        tensors.push((
            name.to_string(),
            vec![v.len()],
            v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ));
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(n, s, d)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), d)
                    .unwrap(),
            )
        })
        .collect();
    let out = safetensors::serialize(views, meta.metadata().clone()).unwrap();
    fs::write(dst, out).unwrap();
}

fn set_in(tensor: &'static str, value: f32) -> impl Fn(&str, &mut [f32]) {
    move |name, v| {
        if name == tensor {
            v[0] = value;
        }
    }
}

fn fusion_with(seg: &Path, depth: &Path, wanted: &[&str]) {
    let b = base();
    let d = scratch();
    let run_dir = d.path().join("run");
    refused_config(
        FUSION,
        &fusion_toml(b, &run_dir, seg, depth),
        &run_dir,
        wanted,
    );
}

#[test]
fn weights_nan_in_the_seg_encoder() {
    let d = scratch();
    let seg = d.path().join("seg.safetensors");
    edit_weights(&base().seg, &seg, set_in("encoder.fc.bias", f32::NAN), &[]);
    fusion_with(
        &seg,
        &base().depth,
        &["seg.safetensors", "encoder.fc.bias", "non-finite"],
    );
}

#[test]
fn weights_inf_in_the_depth_perception() {
    let d = scratch();
    let depth = d.path().join("depth.safetensors");
    edit_weights(
        &base().depth,
        &depth,
        set_in("perception.conv3.bias", f32::INFINITY),
        &[],
    );
    fusion_with(
        &base().seg,
        &depth,
        &["depth.safetensors", "perception.conv3.bias", "non-finite"],
    );
}

#[test]
fn weights_extra_tensor_in_a_producer_file() {
    let d = scratch();
    let depth = d.path().join("depth.safetensors");
    edit_weights(
        &base().depth,
        &depth,
        |_, _| {},
        &[("perception.conv9.bias", vec![0.0; 5])],
    );
    fusion_with(
        &base().seg,
        &depth,
        &["depth.safetensors", "perception.conv9.bias"],
    );
}

#[test]
fn weights_not_safetensors() {
    let d = scratch();
    let seg = d.path().join("seg.safetensors");
    fs::write(&seg, "this is a text file, not weights\n").unwrap();
    fusion_with(&seg, &base().depth, &["seg.safetensors", "safetensors"]);
}

#[test]
fn weights_header_longer_than_the_file() {
    let d = scratch();
    let depth = d.path().join("depth.safetensors");
    let mut bytes = fs::read(&base().depth).unwrap();
    bytes[..8].copy_from_slice(&(1u64 << 40).to_le_bytes());
    fs::write(&depth, bytes).unwrap();
    fusion_with(&base().seg, &depth, &["depth.safetensors"]);
}

fn eval_with(head: &Path, wanted: &[&str]) {
    let b = base();
    let d = scratch();
    let run_dir = d.path().join("eval");
    refused_config(EVAL, &eval_toml(b, &run_dir, head), &run_dir, wanted);
    assert!(tmp_files(d.path()).is_empty());
}

#[test]
fn head_with_nan_weights() {
    let d = scratch();
    let head = d.path().join("fusion.safetensors");
    edit_weights(
        &base().head,
        &head,
        set_in("control.fc2.bias", f32::NAN),
        &[],
    );
    eval_with(
        &head,
        &["fusion.safetensors", "control.fc2.bias", "non-finite"],
    );
}

#[test]
fn head_whose_predictions_overflow() {
    let d = scratch();
    let head = d.path().join("fusion.safetensors");
    // Finite weights whose products are not: the hidden units are >= 10
    // (bias), times 3e38 each overflows f32, so every prediction is +inf.
    let huge = |name: &str, v: &mut [f32]| match name {
        "control.fc1.bias" => v.iter_mut().for_each(|x| *x = 10.0),
        "control.fc2.weight" => v.iter_mut().for_each(|x| *x = 3e38),
        _ => {}
    };
    edit_weights(&base().head, &head, huge, &[]);
    eval_with(&head, &["fusion.safetensors", "non-finite prediction"]);
}

#[test]
fn head_truncated() {
    let d = scratch();
    let head = d.path().join("fusion.safetensors");
    let bytes = fs::read(&base().head).unwrap();
    fs::write(&head, &bytes[..bytes.len() - 7]).unwrap();
    eval_with(&head, &["fusion.safetensors"]);
}

#[test]
fn head_where_a_producer_file_is_expected() {
    eval_with(
        &base().depth.clone(),
        &["depth.safetensors", "not a fusion-train output"],
    );
}

// ---------------------------------------------------------------- training faults

#[test]
fn diverging_training_names_the_learning_rate_and_blocks_no_rerun() {
    let b = base();
    let d = scratch();
    let run_dir = d.path().join("run");
    let toml = depth_toml(&b.train, &run_dir).replace("lr = 0.003", "lr = 1e30");
    let cfg = write(&d.path().join("bad.toml"), &toml);
    refused(
        &run(DEPTH, &["--config", &cfg]),
        &[
            "bad.toml line 10",
            "\"optimiser.lr\"",
            "diverged",
            "run.diverged",
        ],
    );
    assert!(tmp_files(d.path()).is_empty());
    // Nothing left blocks the corrected rerun in the same folder.
    let cfg = write(&d.path().join("good.toml"), &depth_toml(&b.train, &run_dir));
    ok(&run(DEPTH, &["--config", &cfg]));
    assert_eq!(
        tensors(&run_dir.join("depth.safetensors")),
        b.depth_reference
    );
}

/// Polls until `done` holds (at most 60 s).
fn wait_for(what: &str, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Starts depth-train on `cfg`, kills it with SIGKILL once `point` holds
/// (or lets it finish if it ends first), then resumes it with `--resume`:
/// the output must be byte-identical to the uninterrupted run, with no
/// temporary file left.
fn kill_and_resume(point: &str, until: impl Fn(&Path) -> bool) {
    let b = base();
    let d = scratch();
    let run_dir = d.path().join("run");
    let cfg = write(&d.path().join("k.toml"), &depth_toml(&b.train, &run_dir));
    let mut child = Command::new(DEPTH)
        .args(["--config", &cfg])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_for(point, || {
        until(&run_dir) || child.try_wait().unwrap().is_some()
    });
    let _ = child.kill();
    let _ = child.wait();
    let mut left: Vec<String> = fs::read_dir(&run_dir)
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    left.sort();
    eprintln!("killed at {point}: the run folder held {left:?}");
    let out = run(DEPTH, &["--config", &cfg, "--resume"]);
    ok(&out);
    assert_eq!(
        tensors(&run_dir.join("depth.safetensors")),
        b.depth_reference,
        "killed at {point}: resumed weights differ"
    );
    assert!(tmp_files(&run_dir).is_empty(), "{:?}", tmp_files(&run_dir));
}

#[test]
fn kill_before_the_first_checkpoint() {
    kill_and_resume("config.json written", |r| r.join("config.json").exists());
}

#[test]
fn kill_after_the_first_checkpoint() {
    kill_and_resume("checkpoint written", |r| {
        r.join("checkpoint.safetensors").exists()
    });
}

#[test]
fn kill_after_the_second_epoch() {
    kill_and_resume("epoch 2 in metrics.json", |r| {
        fs::read_to_string(r.join("metrics.json")).is_ok_and(|t| t.contains("\"epoch\": 2"))
    });
}

#[test]
fn kill_while_a_file_is_being_written() {
    // A temporary file in the run folder: the kill lands inside an atomic write.
    kill_and_resume("a *.tmp file", |r| !tmp_files(r).is_empty());
}

#[test]
fn stop_after_zero_epochs_then_resume() {
    let b = base();
    let d = scratch();
    let run_dir = d.path().join("run");
    let cfg = write(&d.path().join("s.toml"), &depth_toml(&b.train, &run_dir));
    ok(&run(DEPTH, &["--config", &cfg, "--stop-after", "0"]));
    ok(&run(DEPTH, &["--config", &cfg, "--resume"]));
    assert_eq!(
        tensors(&run_dir.join("depth.safetensors")),
        b.depth_reference
    );
}

#[test]
fn orphan_temp_files_are_removed_on_resume() {
    let b = base();
    let d = scratch();
    let run_dir = d.path().join("run");
    let cfg = write(&d.path().join("o.toml"), &depth_toml(&b.train, &run_dir));
    ok(&run(DEPTH, &["--config", &cfg, "--stop-after", "1"]));
    let orphan = run_dir.join("checkpoint.safetensors.99999.0.tmp");
    fs::write(&orphan, b"half a file").unwrap();
    ok(&run(DEPTH, &["--config", &cfg, "--resume"]));
    assert!(!orphan.exists());
    assert_eq!(
        tensors(&run_dir.join("depth.safetensors")),
        b.depth_reference
    );
}

/// metrics.json without the fields that measure time.
fn metrics_without_timing(path: &Path) -> serde_json::Value {
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                m.retain(|k, _| {
                    !matches!(
                        k.as_str(),
                        // Timings, and the output's path (the run folders differ).
                        "seconds" | "samples_per_s" | "wall_s" | "data_load" | "weights"
                    )
                });
                m.values_mut().for_each(strip);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    let mut v: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(path).unwrap()).unwrap();
    strip(&mut v);
    v
}

#[test]
fn every_metrics_field_survives_a_resume() {
    let b = base();
    let d = scratch();
    let run_dir = d.path().join("run");
    let cfg = write(&d.path().join("m.toml"), &depth_toml(&b.train, &run_dir));
    ok(&run(DEPTH, &["--config", &cfg, "--stop-after", "2"]));
    ok(&run(DEPTH, &["--config", &cfg, "--resume"]));
    let reference = b.train.parent().unwrap().join("runs/depth/metrics.json");
    let (resumed, whole) = (
        metrics_without_timing(&run_dir.join("metrics.json")),
        metrics_without_timing(&reference),
    );
    assert_eq!(
        resumed, whole,
        "resumed:\n{resumed:#}\nuninterrupted:\n{whole:#}"
    );
}

#[test]
fn kill_during_evaluate_then_rerun() {
    let b = base();
    let d = scratch();
    let run_dir = d.path().join("eval");
    let cfg = write(&d.path().join("e.toml"), &eval_toml(b, &run_dir, &b.head));
    let partial = d.path().join(".eval.partial");
    let mut child = Command::new(EVAL)
        .args(["--config", &cfg])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_for("the partial report folder", || {
        partial.exists() || child.try_wait().unwrap().is_some()
    });
    let _ = child.kill();
    let _ = child.wait();
    ok(&run(EVAL, &["--config", &cfg]));
    assert!(run_dir.join("report.json").is_file());
    assert!(!partial.exists());
    // The model's name holds a comma: predictions.csv still reads strictly.
    let mut r = csv::ReaderBuilder::new()
        .flexible(false)
        .from_path(run_dir.join("predictions.csv"))
        .unwrap();
    let width = r.headers().unwrap().len();
    let mut n = 0;
    for rec in r.records() {
        let rec = rec.unwrap();
        assert_eq!((rec.len(), &rec[0]), (width, "conditional, blank RGB"));
        n += 1;
    }
    assert!(n > 0);
}

#[test]
fn full_disk_then_resume() {
    let b = base();
    let d = scratch();
    let mnt = d.path().join("small");
    fs::create_dir_all(&mnt).unwrap();
    // Room for config.json and metrics, not for a checkpoint (~60 kB).
    let mounted = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=40k", "tmpfs"])
        .arg(&mnt)
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !mounted {
        eprintln!("full_disk_then_resume: skipped: `mount -t tmpfs` is not allowed here");
        return;
    }
    struct Unmount(PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(&self.0).status();
        }
    }
    let _guard = Unmount(mnt.clone());
    let run_dir = mnt.join("run");
    let cfg = write(&d.path().join("f.toml"), &depth_toml(&b.train, &run_dir));
    refused(
        &run(DEPTH, &["--config", &cfg]),
        &["run/", "No space left on device"],
    );
    assert!(tmp_files(&run_dir).is_empty(), "{:?}", tmp_files(&run_dir));
    // Room again: the documented command continues the run.
    let grown = Command::new("mount")
        .args(["-o", "remount,size=8m"])
        .arg(&mnt)
        .status()
        .unwrap();
    assert!(grown.success());
    ok(&run(DEPTH, &["--config", &cfg, "--resume"]));
    assert_eq!(
        tensors(&run_dir.join("depth.safetensors")),
        b.depth_reference
    );
}
