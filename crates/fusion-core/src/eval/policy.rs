//! The trained model as a driving policy: one camera frame in, the steer and
//! the head's status signals out. Closed-loop driving in `evaluate` and the
//! policy server (`serve`) both call [`steer_frame`], so a frame sent to the
//! server is computed exactly as the same frame in evaluate's drives.
//!
//! [`Policy::load`] builds the policy from three files, read as evaluate
//! reads them (`artifacts`): a fusion head (fusion-train's output, which
//! records the sizes and the sha256 of the producers it was trained on) and
//! the seg / depth files it was trained on.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::artifacts::{check_stage, load_producers, read_head};
use crate::data::Images;
use crate::error::{Error, Result};
use crate::features::bank::{probe_rows, rgb_probes};
use crate::models::{DepthNet, FusionHead, FusionMode, SegNet};

/// Which sensors a request blanks (the paper's failed sensor: all-zero input).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Blank {
    pub rgb: bool,
    pub depth: bool,
}

/// What the model says about one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyOutput {
    /// The steer to apply: `raw` clamped to [-1, 1], as closed-loop driving applies it.
    pub steer: f64,
    /// The head's linear output (evaluate's open-loop prediction).
    pub raw: f64,
    /// `[depth, rgb]`: M_D, M_E (`multiplier`) or the gates (`weighted-sum`).
    pub multipliers: Option<[f64; 2]>,
    /// The conditional vector C (`conditional`).
    pub conditional: Option<Vec<f64>>,
}

/// Runs the frozen producers and the head on the single sample of `images`
/// (built by `Images::from_frame` or from raw pixels), blanking the sensors
/// `blank` names.
pub fn steer_frame(
    seg: &SegNet,
    depth: &DepthNet,
    head: &FusionHead,
    images: &Images,
    blank: Blank,
) -> Result<PolicyOutput> {
    FrameSteerer::new(seg, depth, head, blank).steer(images)
}

/// What the producers make of one sensor's input: the depth features, or
/// the seg embedding; plus that sensor's health probes when the head reads
/// them (the seg decoder's mean entropy and the encoder's appearance
/// statistics; the depth map's invalid and far fractions).
#[derive(Clone)]
struct SensorOutput {
    features: Tensor,
    probes: Option<Vec<f32>>,
}

/// [`steer_frame`] for a run of frames with the same nets and blanking (a
/// drive). A blanked sensor's input is all zeros on every frame, so its
/// producer pass (and probes) gives the same bits every time: it is run
/// once, on the first frame, and reused.
pub struct FrameSteerer<'a> {
    seg: &'a SegNet,
    depth: &'a DepthNet,
    head: &'a FusionHead,
    blank: Blank,
    blanked_depth: Option<SensorOutput>,
    blanked_rgb: Option<SensorOutput>,
    rgb_buf: Vec<f32>,
    depth_buf: Vec<f32>,
}

impl<'a> FrameSteerer<'a> {
    pub fn new(
        seg: &'a SegNet,
        depth: &'a DepthNet,
        head: &'a FusionHead,
        blank: Blank,
    ) -> FrameSteerer<'a> {
        FrameSteerer {
            seg,
            depth,
            head,
            blank,
            blanked_depth: None,
            blanked_rgb: None,
            rgb_buf: Vec::new(),
            depth_buf: Vec::new(),
        }
    }

    /// The depth producer's output on `images`' frame, or the blank map's.
    fn depth_output(&mut self, images: &Images) -> Result<SensorOutput> {
        let (net, blank, probes) = (self.depth, self.blank.depth, self.head.needs_probes());
        let buf = &mut self.depth_buf;
        once_if_blanked(&mut self.blanked_depth, blank, || {
            let side = images.side;
            let input = if blank {
                Tensor::zeros((1, 1, side, side), DType::F32, &Device::Cpu)?
            } else {
                images.depth_batch(&[0], buf, &Device::Cpu)?
            };
            let features = net.features(&input)?; // [1, 5]
            let probes = if probes {
                // The health head's probes, as features::bank computes them.
                let map = input.flatten_all()?.to_vec1::<f32>()?;
                Some(crate::models::health::depth_probes(&map).to_vec())
            } else {
                None
            };
            Ok(SensorOutput { features, probes })
        })
    }

    /// The seg encoder's output on `images`' frame, or the blank image's.
    fn rgb_output(&mut self, images: &Images) -> Result<SensorOutput> {
        let (net, blank, probes) = (self.seg, self.blank.rgb, self.head.needs_probes());
        let buf = &mut self.rgb_buf;
        once_if_blanked(&mut self.blanked_rgb, blank, || {
            let side = images.side;
            let input = if blank {
                Tensor::zeros((1, 3, side, side), DType::F32, &Device::Cpu)?
            } else {
                images.rgb_batch(&[0], buf, &Device::Cpu)?
            };
            Ok(if probes {
                // The entropy and appearance probes, as features::bank computes them.
                let (features, q) = rgb_probes(net, &input)?; // [1, 64], [RGB_PROBES]
                SensorOutput {
                    features,
                    probes: Some(q),
                }
            } else {
                // [1, 64], as fusion-train's and evaluate's feature cache.
                SensorOutput {
                    features: net.embed(&input)?,
                    probes: None,
                }
            })
        })
    }

    /// The policy's output on the single sample of `images`.
    pub fn steer(&mut self, images: &Images) -> Result<PolicyOutput> {
        let d = self.depth_output(images)?;
        let e = self.rgb_output(images)?;
        let probes = match (&e.probes, &d.probes) {
            (Some(rgb), Some(depth)) => Some(probe_rows(
                [(rgb.as_slice(), depth.as_slice())],
                &Device::Cpu,
            )?),
            _ => None,
        };
        let out = self
            .head
            .forward_with_probes(&d.features, &e.features, probes.as_ref())?;
        let raw = f64::from(out.steer.flatten_all()?.to_vec1::<f32>()?[0]);
        let row = |t: Option<Tensor>| -> Result<Option<Vec<f64>>> {
            Ok(match t {
                Some(t) => Some(
                    t.flatten_all()?
                        .to_vec1::<f32>()?
                        .into_iter()
                        .map(f64::from)
                        .collect(),
                ),
                None => None,
            })
        };
        Ok(PolicyOutput {
            steer: raw.clamp(-1.0, 1.0),
            raw,
            multipliers: row(out.multipliers)?.map(|m| [m[0], m[1]]),
            conditional: row(out.conditional)?,
        })
    }
}

/// `compute`'s output; for a blanked sensor, whose input is the same zeros on
/// every frame, the one computed on the first frame, kept in `cache`.
fn once_if_blanked(
    cache: &mut Option<SensorOutput>,
    blanked: bool,
    compute: impl FnOnce() -> Result<SensorOutput>,
) -> Result<SensorOutput> {
    if let Some(out) = cache {
        return Ok(out.clone());
    }
    let out = compute()?;
    if blanked {
        *cache = Some(out.clone());
    }
    Ok(out)
}

/// A file the policy was built from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Source {
    pub path: PathBuf,
    pub sha256: String,
}

/// The frozen seg encoder, the frozen depth perception and a fusion head.
pub struct Policy {
    pub seg: SegNet,
    pub depth: DepthNet,
    pub head: FusionHead,
    pub mode: FusionMode,
    /// Size S of the conditional vector (`conditional` heads).
    pub cond_size: usize,
    /// Side of the square frames the nets take.
    pub side: usize,
    /// Depth clip of the depth net's input, metres.
    pub max_depth_m: f32,
    pub head_file: Source,
    pub seg_file: Source,
    pub depth_file: Source,
}

/// Where [`Policy::load`] takes its three files from; `config` names the
/// file whose fields `seg`, `depth` and `head` are reported in errors.
pub struct PolicyFiles<'a> {
    pub config: &'a Path,
    pub seg: &'a Path,
    pub depth: &'a Path,
    pub head: &'a Path,
    /// The head's mode, when the caller states one (checked against the file).
    pub mode: Option<FusionMode>,
}

impl Policy {
    /// Loads the head, then the producers with the sizes the head was trained
    /// with; refuses producers other than those the head was trained on.
    pub fn load(files: &PolicyFiles<'_>) -> Result<Policy> {
        let hf = read_head(files.head)?;
        if let Some(mode) = files.mode.filter(|m| *m != hf.train_cfg.head.mode) {
            return Err(Error::field(
                files.config,
                None,
                "mode",
                format!(
                    "{mode:?}, but {} holds a {:?} head",
                    files.head.display(),
                    hf.train_cfg.head.mode
                ),
            ));
        }
        // A producer from the wrong stage is named as such before its
        // tensors are looked at.
        for (file, stage) in [(files.seg, "seg"), (files.depth, "depth")] {
            let bytes = std::fs::read(file).map_err(|e| Error::io(file, e))?;
            check_stage(file, &bytes, stage)?;
        }
        let mut cfg = hf.train_cfg.clone();
        cfg.seg.weights = files.seg.to_path_buf();
        cfg.depth.weights = files.depth.to_path_buf();
        let producers = load_producers(&cfg)?;
        for (role, file, sha) in [
            ("seg", files.seg, &producers.seg_file.sha256),
            ("depth", files.depth, &producers.depth_file.sha256),
        ] {
            if hf.inputs[role]["sha256"].as_str() != Some(sha.as_str()) {
                return Err(Error::field(
                    files.config,
                    None,
                    role,
                    format!(
                        "{} is not the {role} model {} was trained on (sha256 differs; it was trained on {})",
                        file.display(),
                        files.head.display(),
                        hf.inputs[role]["path"].as_str().unwrap_or("an unrecorded file")
                    ),
                ));
            }
        }
        Ok(Policy {
            seg: producers.seg,
            depth: producers.depth,
            head: hf.head,
            mode: cfg.head.mode,
            cond_size: cfg.head.cond_size,
            side: cfg.seg.model.image_size,
            max_depth_m: cfg.depth.max_depth_m,
            head_file: Source {
                path: files.head.to_path_buf(),
                sha256: hf.sha256,
            },
            seg_file: Source {
                path: files.seg.to_path_buf(),
                sha256: producers.seg_file.sha256.clone(),
            },
            depth_file: Source {
                path: files.depth.to_path_buf(),
                sha256: producers.depth_file.sha256.clone(),
            },
        })
    }

    /// A policy of nets built in memory (the benchmark's random weights);
    /// its files are reported as `(in memory)`.
    pub fn from_models(
        seg: SegNet,
        depth: DepthNet,
        head: FusionHead,
        head_cfg: &crate::models::FusionConfig,
        side: usize,
        max_depth_m: f32,
    ) -> Policy {
        let none = || Source {
            path: PathBuf::from("(in memory)"),
            sha256: String::new(),
        };
        Policy {
            seg,
            depth,
            head,
            mode: head_cfg.mode,
            cond_size: head_cfg.cond_size,
            side,
            max_depth_m,
            head_file: none(),
            seg_file: none(),
            depth_file: none(),
        }
    }

    /// [`steer_frame`] with this policy's nets.
    pub fn infer(&self, images: &Images, blank: Blank) -> Result<PolicyOutput> {
        steer_frame(&self.seg, &self.depth, &self.head, images, blank)
    }
}
