//! What an evaluation reads (docs/evaluation.md): the fusion heads, the
//! frozen producers they were all trained on, and the test sets, decoded
//! once with their features, each checked against the others first.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};

use super::catalogue::catalogue_slots;
use candle_nn::{VarBuilder, VarMap};
use fusion_sim::{SimConfig, Weather};
use serde_json::Value;

use super::report::FileRef;
use crate::config::eval::EvalConfig;
use crate::config::fusion::FusionTrainConfig;
use crate::data::{cache::CachePolicy, Dataset, Images, LabelRemap, Wanted, DATASET_JSON};
use crate::error::{Error, Result};
use crate::features::bank::{self, SensorBank};
use crate::features::frozen::{sha256_hex, CONFIG_KEY, INPUTS_KEY, STAGE_KEY};
use crate::features::store;
use crate::models::{DepthNet, FusionHead, SegNet};
use crate::reporter::Reporter;
use crate::runtime::Phases;
use crate::train::checkpoint::load_weights_strict;

/// A loaded head with what it was built from.
pub struct Head {
    pub entry: usize,
    pub seed: u64,
    pub path: PathBuf,
    pub sha256: String,
    pub head: FusionHead,
}

/// The frozen producers, whole (the decoder for reconstructions, the depth
/// net's control for the depth-only baseline).
pub struct Producers {
    pub seg: SegNet,
    pub depth: DepthNet,
    pub max_depth_m: f32,
    pub seg_file: FileRef,
    pub depth_file: FileRef,
}

/// A decoded test set and its producer outputs.
pub struct TestSet {
    pub path: PathBuf,
    pub dataset: Dataset,
    pub weather: Weather,
    pub images: Images,
    /// Clean, blank and (training weather) the catalogue's failures, with probes.
    pub bank: SensorBank,
    /// Training counterpart of each catalogue slot (`corruption`, `none`).
    pub rgb_training: Vec<&'static str>,
    pub depth_training: Vec<&'static str>,
}

fn file_sha(path: &Path) -> Result<String> {
    Ok(sha256_hex(
        &std::fs::read(path).map_err(|e| Error::io(path, e))?,
    ))
}

/// A fusion-train output, read.
pub struct HeadFile {
    pub head: FusionHead,
    /// The config it was trained with (from its metadata).
    pub train_cfg: FusionTrainConfig,
    /// `fusion.inputs`: path, prefix and sha256 of the producers it was trained on.
    pub inputs: Value,
    pub sha256: String,
}

/// The `fusion.stage` metadata of the safetensors file `path` (`bytes`):
/// refuses a file that is not safetensors or was written by another stage.
pub fn check_stage(path: &Path, bytes: &[u8], stage: &str) -> Result<HashMap<String, String>> {
    let metadata = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| Error::weights(path, format!("not a safetensors file: {e}")))?
        .1
        .metadata()
        .clone()
        .unwrap_or_default();
    match metadata.get(STAGE_KEY).map(String::as_str) {
        Some(s) if s == stage => Ok(metadata),
        Some(other) => Err(Error::weights(
            path,
            format!("not a {stage}-train output (it is a {other}-train output)"),
        )),
        None => Err(Error::weights(
            path,
            format!("not a {stage}-train output (no {STAGE_KEY} metadata)"),
        )),
    }
}

/// Reads a fusion head from fusion-train's output `path`; refuses another
/// stage's file or one without its training config.
pub fn read_head(path: &Path) -> Result<HeadFile> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let metadata = check_stage(path, &bytes, "fusion")?;
    let train_cfg: FusionTrainConfig = metadata
        .get(CONFIG_KEY)
        .and_then(|t| serde_json::from_str(t).ok())
        .ok_or_else(|| {
            Error::weights(
                path,
                format!("metadata {CONFIG_KEY} is missing or not a fusion-train config"),
            )
        })?;
    // The sizes the head is built with come from the file: checked like a
    // config's (a damaged file must not ask for an allocation that aborts).
    train_cfg.validate(path)?;
    let inputs: Value = metadata
        .get(INPUTS_KEY)
        .and_then(|t| serde_json::from_str(t).ok())
        .unwrap_or(Value::Null);
    let vm = VarMap::new();
    let head = FusionHead::new(
        &train_cfg.head,
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )?;
    if head.has_depth_net_fallback() {
        // A gated head written before the fallback existed lacks it.
        let names = safetensors::SafeTensors::deserialize(&bytes)
            .map(|st| {
                st.names()
                    .into_iter()
                    .map(str::to_string)
                    .collect::<Vec<String>>()
            })
            .unwrap_or_default();
        for t in crate::models::fusion::FALLBACK_TENSORS {
            let name = format!("{}.gate.{t}", crate::models::fusion::HEALTH_PREFIX);
            if !names.contains(&name) {
                return Err(Error::weights(
                    path,
                    format!("head.gate_fallback = \"depth-net\" but the file has no tensor {name} (the depth net's control layers): retrain it with fusion-train"),
                ));
            }
        }
    }
    load_weights_strict(path, &vm)?;
    Ok(HeadFile {
        head,
        train_cfg,
        inputs,
        sha256: sha256_hex(&bytes),
    })
}

/// Head `path` of model entry `entry`, checked against the entry's mode.
pub fn load_head(
    cfg: &EvalConfig,
    config_path: &Path,
    entry: usize,
    path: &Path,
) -> Result<(Head, FusionTrainConfig, Value)> {
    let want = &cfg.models[entry];
    let hf = read_head(path)?;
    if hf.train_cfg.head.mode != want.mode {
        return Err(Error::field(
            config_path,
            None,
            format!("models[{entry}].mode"),
            format!(
                "{:?} is {:?}, but {} holds a {:?} head",
                want.name,
                want.mode,
                path.display(),
                hf.train_cfg.head.mode
            ),
        ));
    }
    let h = Head {
        entry,
        seed: hf.train_cfg.training.seed,
        path: path.to_path_buf(),
        sha256: hf.sha256,
        head: hf.head,
    };
    Ok((h, hf.train_cfg, hf.inputs))
}

pub fn load_producers(train_cfg: &FusionTrainConfig) -> Result<Producers> {
    let dev = Device::Cpu;
    let seg_vm = VarMap::new();
    let seg = SegNet::new(
        &train_cfg.seg.model,
        VarBuilder::from_varmap(&seg_vm, DType::F32, &dev),
    )?;
    load_weights_strict(&train_cfg.seg.weights, &seg_vm)?;
    let depth_vm = VarMap::new();
    let depth = DepthNet::new(
        &train_cfg.depth.model,
        VarBuilder::from_varmap(&depth_vm, DType::F32, &dev),
    )?;
    load_weights_strict(&train_cfg.depth.weights, &depth_vm)?;
    let file = |p: &Path| -> Result<FileRef> {
        Ok(FileRef {
            path: p.display().to_string(),
            sha256: file_sha(p)?,
        })
    };
    // Every use here is inference: detached weights record no autograd
    // graph (the same ops, so the same bits, with less bookkeeping).
    Ok(Producers {
        seg: seg.detached(),
        depth: depth.detached(),
        max_depth_m: train_cfg.depth.max_depth_m,
        seg_file: file(&train_cfg.seg.weights)?,
        depth_file: file(&train_cfg.depth.weights)?,
    })
}

/// Every configured head, and the producers they were all trained on (read
/// from the first head's metadata; every other head must name the same files).
pub fn load_heads(cfg: &EvalConfig, config_path: &Path) -> Result<(Vec<Head>, Producers)> {
    // Heads, and the producers they were all trained on.
    let mut heads = Vec::new();
    let mut producers: Option<(Producers, FusionTrainConfig)> = None;
    for (i, entry) in cfg.models.iter().enumerate() {
        for path in &entry.weights {
            let (head, train_cfg, inputs) = load_head(cfg, config_path, i, path)?;
            if producers.is_none() {
                producers = Some((load_producers(&train_cfg)?, train_cfg.clone()));
            }
            let (p, _) = producers.as_ref().expect("set above");
            for (role, file) in [("seg", &p.seg_file), ("depth", &p.depth_file)] {
                if inputs[role]["sha256"].as_str() != Some(file.sha256.as_str()) {
                    return Err(Error::weights(
                        path,
                        format!("was trained on another {role} model than {} (sha256 differs): all heads must share their producers", file.path),
                    ));
                }
            }
            heads.push(head);
        }
    }
    let (producers, _) = producers.expect("at least one model (checked by the config)");
    Ok((heads, producers))
}

pub fn open_test_sets(cfg: &EvalConfig) -> Result<Vec<(PathBuf, Dataset)>> {
    let train = Dataset::open(&cfg.train_data)?;
    let mut out = Vec::new();
    for path in &cfg.test_data {
        let ds = Dataset::open(path)?;
        if ds.camera() != train.camera() {
            return Err(Error::field(
                path.join(DATASET_JSON),
                None,
                "camera",
                format!(
                    "differs from the training set's ({}): a model trained on one camera is not tested on another",
                    cfg.train_data.join(DATASET_JSON).display()
                ),
            ));
        }
        if out
            .iter()
            .any(|(_, d): &(PathBuf, Dataset)| d.info().spec.weather == ds.info().spec.weather)
        {
            return Err(Error::invalid(
                path,
                "a second test set of the same weather",
            ));
        }
        out.push((path.clone(), ds));
    }
    Ok(out)
}

/// Decodes each test set once (or reads its decoded cache) and caches its
/// features through the producers; times both per set in `phases`.
pub fn load_test_sets(
    cfg: &EvalConfig,
    datasets: Vec<(PathBuf, Dataset)>,
    remap: &LabelRemap,
    producers: &Producers,
    reporter: &Reporter,
    phases: &mut Phases,
) -> Result<Vec<TestSet>> {
    let policy = CachePolicy::from_env()?;
    let train_weather = Dataset::open(&cfg.train_data)?.info().spec.weather;
    let mut sets = Vec::new();
    for (path, ds) in datasets {
        crate::data::images::check_image_size(&ds, 128)?;
        let weather = ds.info().spec.weather;
        let mark = Phases::mark();
        let (images, load) = Images::load_cached(
            &ds,
            Wanted {
                rgb: true,
                labels: Some(remap),
                depth_max_m: Some(producers.max_depth_m),
            },
            &policy,
        )?;
        phases.record(&format!("images {weather}"), mark);
        // The catalogue's failures are applied to the training weather's set.
        let (rgb_slots, depth_slots) = if weather == train_weather {
            catalogue_slots()
        } else {
            (Vec::new(), Vec::new())
        };
        let (rgb_slots, rgb_training): (Vec<_>, Vec<_>) = rgb_slots.into_iter().unzip();
        let (depth_slots, depth_training): (Vec<_>, Vec<_>) = depth_slots.into_iter().unzip();
        let mut notes = load.notes.clone();
        let mark = Phases::mark();
        let (bank, bank_source) = store::build_stored(
            &bank::Producers {
                seg: &producers.seg,
                depth: &producers.depth,
                probes: true,
                decoder: true,
                // Segmentation's scores take the clean rows' classes from
                // the entropy probe's decoder pass (eval::predict::segment_set).
                classes: true,
                max_depth_m: producers.max_depth_m,
                batch: cfg.batch,
            },
            &store::BankInputs {
                seg_sha256: &producers.seg_file.sha256,
                depth_sha256: &producers.depth_file.sha256,
            },
            &ds,
            &images,
            &rgb_slots,
            &depth_slots,
            &policy,
            &mut notes,
        )?;
        phases.record(&format!("features {weather}"), mark);
        for note in &notes {
            reporter.line(format!("evaluate: note: {note}"));
        }
        reporter.progress(format!(
            "evaluate: {} ({weather}): {} samples {}, encoded ({})",
            path.display(),
            images.n,
            load.describe(),
            bank_source.describe()
        ));
        sets.push(TestSet {
            path,
            dataset: ds,
            weather,
            images,
            bank,
            rgb_training,
            depth_training,
        });
    }
    Ok(sets)
}

/// Simulator settings the test set was recorded with (None for CARLA recordings).
pub fn sim_config(ds: &Dataset) -> Option<SimConfig> {
    let sim = ds
        .info()
        .spec
        .generator
        .as_ref()?
        .get("config")?
        .get("sim")?;
    serde_json::from_value(sim.clone()).ok()
}
