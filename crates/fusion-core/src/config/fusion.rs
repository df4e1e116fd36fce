//! Configuration of `fusion-train` (`configs/*/fusion-<mode>.toml`).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::depth::{check_max_depth, DEFAULT_MAX_DEPTH_M};
use super::limits;
use crate::error::{Error, Result};
use crate::models::{DepthNetConfig, FusionConfig, SegNetConfig};
use crate::train::{AdamWConfig, FailureConfig, LoopConfig};

fn encoder() -> String {
    "encoder".into()
}

fn perception() -> String {
    "perception".into()
}

fn default_max_depth() -> f32 {
    DEFAULT_MAX_DEPTH_M
}

fn default_extract_batch() -> usize {
    64
}

/// The frozen segmentation encoder (`[seg]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrozenSeg {
    /// `seg.safetensors` written by seg-train.
    pub weights: PathBuf,
    /// Prefix of the encoder's tensors in that file.
    #[serde(default = "encoder")]
    pub prefix: String,
    /// Sizes of the net that wrote it (must match the file's shapes).
    #[serde(default)]
    pub model: SegNetConfig,
}

/// The frozen depth perception (`[depth]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrozenDepth {
    /// `depth.safetensors` written by depth-train.
    pub weights: PathBuf,
    /// Prefix of the perception's tensors in that file.
    #[serde(default = "perception")]
    pub prefix: String,
    /// Depth clip used by depth-train (checked against the file's metadata).
    #[serde(default = "default_max_depth")]
    pub max_depth_m: f32,
    #[serde(default)]
    pub model: DepthNetConfig,
}

/// `fusion-train`: the fusion head on cached frozen features with failure injection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionTrainConfig {
    /// Output folder (weights, config.json, metrics.json, checkpoint).
    pub run_dir: PathBuf,
    /// Training dataset folder (RGB and depth of the same frames).
    pub train_data: PathBuf,
    /// Batch size of the one-off feature extraction.
    #[serde(default = "default_extract_batch")]
    pub extract_batch: usize,
    pub seg: FrozenSeg,
    pub depth: FrozenDepth,
    #[serde(default)]
    pub head: FusionConfig,
    #[serde(default)]
    pub failure: FailureConfig,
    #[serde(default)]
    pub training: LoopConfig,
    #[serde(default)]
    pub optimiser: AdamWConfig,
}

impl FusionTrainConfig {
    /// Reads `path` strictly and checks ranges; errors name the file and field.
    pub fn load(path: &Path) -> Result<Self> {
        super::load_checked(path, |c: &Self| c.validate(path))
    }

    /// Parses `text` (read from `path`) like [`load`](Self::load).
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        super::parse_checked(text, path, |c: &Self| c.validate(path))
    }

    /// Range checks the types cannot express; errors name `path` and the field.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let cfg = self;
        super::check_common(path, &cfg.training, &cfg.optimiser)?;
        check_max_depth(path, "depth.max_depth_m", cfg.depth.max_depth_m)?;
        limits::check_size(path, "extract_batch", cfg.extract_batch, limits::MAX_BATCH)?;
        limits::check_seg_model(path, "seg.model.", &cfg.seg.model, cfg.extract_batch)?;
        limits::check_depth_model(path, "depth.model.", &cfg.depth.model, cfg.extract_batch)?;
        limits::check_fusion_head(path, "head.", &cfg.head, cfg.training.batch_size)?;
        cfg.failure.validate().map_err(|e| match e {
            Error::Setting { field, msg } => Error::field(path, None, field, msg),
            e => Error::field(path, None, "failure", e.to_string()),
        })?;
        let fdim = cfg.depth.model.feature_dim().map_err(|e| {
            Error::field(path, None, "depth.model", crate::error::candle_message(&e))
        })?;
        if cfg.head.depth_dim != fdim {
            return Err(Error::field(
                path,
                None,
                "head.depth_dim",
                format!(
                    "{} but the depth net gives {fdim} features",
                    cfg.head.depth_dim
                ),
            ));
        }
        if let Some(fa) = cfg.head.gate_false_alarm {
            if cfg.head.mode != crate::models::fusion::FusionMode::HealthConditional {
                return Err(Error::field(
                    path,
                    None,
                    "head.gate_false_alarm",
                    "only a health-conditional head has a health gate",
                ));
            }
            if !(fa > 0.0 && fa <= 0.5) {
                return Err(Error::field(
                    path,
                    None,
                    "head.gate_false_alarm",
                    format!("{fa}: a fraction of clean frames in (0, 0.5]"),
                ));
            }
        }
        if cfg.head.path_blend.is_some() && cfg.head.gate_false_alarm.is_none() {
            return Err(Error::field(
                path,
                None,
                "head.path_blend",
                "blends the paths of frames the health gate passes: set head.gate_false_alarm too",
            ));
        }
        if cfg.head.gate_fallback.is_some() && cfg.head.gate_false_alarm.is_none() {
            return Err(Error::field(
                path,
                None,
                "head.gate_fallback",
                "is the health gate's fallback: set head.gate_false_alarm too",
            ));
        }
        if cfg.head.fallback() == Some(crate::models::fusion::GateFallback::DepthNet)
            && cfg.depth.model.hidden != cfg.head.control_hidden
        {
            return Err(Error::field(
                path,
                None,
                "head.gate_fallback",
                format!(
                    "\"depth-net\" copies the depth net's control (depth.model.hidden = {}) into the head, whose control_hidden is {}: they must be equal",
                    cfg.depth.model.hidden, cfg.head.control_hidden
                ),
            ));
        }
        if cfg.head.embedding_dim != cfg.seg.model.embedding_dim {
            return Err(Error::field(
                path,
                None,
                "head.embedding_dim",
                format!(
                    "{} but seg.model.embedding_dim is {}",
                    cfg.head.embedding_dim, cfg.seg.model.embedding_dim
                ),
            ));
        }
        Ok(())
    }
}
