//! Configuration of `evaluate`: which test sets, which trained heads, and
//! which experiments of the paper to run on them.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::models::FusionMode;

/// Which sensors feed the model; a failed sensor's input is zeroed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Sensors {
    Both,
    /// RGB input zeroed.
    DepthOnly,
    /// Depth input zeroed.
    RgbOnly,
}

impl Sensors {
    pub const ALL: [Sensors; 3] = [Sensors::Both, Sensors::DepthOnly, Sensors::RgbOnly];

    /// The name used in configs, CSV and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Sensors::Both => "both",
            Sensors::DepthOnly => "depth-only",
            Sensors::RgbOnly => "rgb-only",
        }
    }

    /// The paper's wording.
    pub fn label(self) -> &'static str {
        match self {
            Sensors::Both => "Both sensors",
            Sensors::DepthOnly => "Depth only",
            Sensors::RgbOnly => "RGB only",
        }
    }

    pub fn depth_works(self) -> bool {
        self != Sensors::RgbOnly
    }

    pub fn rgb_works(self) -> bool {
        self != Sensors::DepthOnly
    }
}

/// One trained head (one weights file per seed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelEntry {
    /// Name in the report, e.g. "conditional S=1".
    pub name: String,
    /// The mode the file must hold (checked against its metadata).
    pub mode: FusionMode,
    /// `fusion.safetensors` files, one per training seed.
    pub weights: Vec<PathBuf>,
}

/// Closed-loop driving (the paper's videos).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClosedLoopConfig {
    /// Run it at all (needs test sets recorded by the built-in simulator).
    #[serde(default = "yes")]
    pub enabled: bool,
    /// Test episodes driven per weather (all when absent).
    #[serde(default)]
    pub episodes: Option<usize>,
    #[serde(default)]
    pub drive: DriveConfig,
}

fn yes() -> bool {
    true
}

impl Default for ClosedLoopConfig {
    fn default() -> Self {
        ClosedLoopConfig {
            enabled: true,
            episodes: None,
            drive: DriveConfig::default(),
        }
    }
}

/// The whole `evaluate` TOML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    /// Output folder: report.md, report.json, predictions.csv, figures. Must not exist.
    pub run_dir: PathBuf,
    /// The training set: test sets must share its camera.
    pub train_data: PathBuf,
    /// Test sets, one per weather (ClearNoon and MidRainSunset in the paper).
    pub test_data: Vec<PathBuf>,
    /// Label remap table the segmentation net was trained with.
    pub labels: PathBuf,
    /// Sensor configurations to test.
    #[serde(default = "all_sensors")]
    pub sensors: Vec<Sensors>,
    /// The model of the paper's Huber table and of closed-loop cases 1-6.
    pub main_model: String,
    /// A `multiplier` model: multiplier traces and closed-loop cases 7-9.
    #[serde(default)]
    pub traces_model: Option<String>,
    /// Every head to evaluate (the ablation table lists them all).
    pub models: Vec<ModelEntry>,
    /// RGB / ground truth / reconstruction samples per weather in the figure.
    #[serde(default = "three")]
    pub reconstruction_samples: usize,
    /// Batch size of feature extraction and segmentation.
    #[serde(default = "default_batch")]
    pub batch: usize,
    #[serde(default)]
    pub closed_loop: ClosedLoopConfig,
}

fn all_sensors() -> Vec<Sensors> {
    Sensors::ALL.to_vec()
}

fn three() -> usize {
    3
}

fn default_batch() -> usize {
    64
}

impl EvalConfig {
    pub fn load(path: &Path) -> Result<EvalConfig> {
        super::load_checked(path, |c: &Self| c.validate(path))
    }

    /// Parses `text` (read from `path`) like [`load`](Self::load).
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        super::parse_checked(text, path, |c: &Self| c.validate(path))
    }

    /// Range checks the types cannot express; errors name `path` and the field.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let field = |name: &str, msg: String| Error::field(path, None, name, msg);
        if self.test_data.is_empty() {
            return Err(field("test_data", "needs at least one test set".into()));
        }
        if self.sensors.is_empty() {
            return Err(field(
                "sensors",
                "needs at least one sensor configuration".into(),
            ));
        }
        if self.models.is_empty() {
            return Err(field(
                "models",
                "needs at least one [[models]] entry".into(),
            ));
        }
        super::limits::check_size(path, "batch", self.batch, super::limits::MAX_BATCH)?;
        if self.reconstruction_samples > 64 {
            return Err(field(
                "reconstruction_samples",
                format!(
                    "{} is more than 64 rows of a figure",
                    self.reconstruction_samples
                ),
            ));
        }
        if self.closed_loop.episodes == Some(0) {
            return Err(field(
                "closed_loop.episodes",
                "must be at least 1 (or `closed_loop.enabled = false`)".into(),
            ));
        }
        let drive = &self.closed_loop.drive;
        if !(1..=100_000).contains(&drive.max_steps) {
            return Err(field(
                "closed_loop.drive.max_steps",
                format!(
                    "must be in 1..=100000 steps (10 Hz), got {}",
                    drive.max_steps
                ),
            ));
        }
        if !(drive.exit_margin_m.is_finite() && drive.exit_margin_m >= 0.0) {
            return Err(field(
                "closed_loop.drive.exit_margin_m",
                format!("must be a distance >= 0 m, got {}", drive.exit_margin_m),
            ));
        }
        if !(1..=20).contains(&drive.junctions) {
            return Err(field(
                "closed_loop.drive.junctions",
                format!("must be in 1..=20, got {}", drive.junctions),
            ));
        }
        for (i, m) in self.models.iter().enumerate() {
            if m.weights.is_empty() {
                return Err(field(
                    &format!("models[{i}].weights"),
                    "lists no file".into(),
                ));
            }
            if self.models[..i].iter().any(|o| o.name == m.name) {
                return Err(field(
                    &format!("models[{i}].name"),
                    format!("{:?} is used twice", m.name),
                ));
            }
        }
        let find = |name: &str| self.models.iter().find(|m| m.name == name);
        if find(&self.main_model).is_none() {
            return Err(field(
                "main_model",
                format!(
                    "{:?} is not the name of any [[models]] entry",
                    self.main_model
                ),
            ));
        }
        if let Some(t) = &self.traces_model {
            match find(t) {
                None => {
                    return Err(field(
                        "traces_model",
                        format!("{t:?} is not the name of any [[models]] entry"),
                    ))
                }
                Some(m) if m.mode != FusionMode::Multiplier => {
                    return Err(field(
                        "traces_model",
                        format!("{t:?} is not a multiplier model"),
                    ))
                }
                _ => {}
            }
        }
        Ok(())
    }
}

/// How long a drive may last and when it counts as through the turn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriveConfig {
    /// Step budget (10 Hz).
    pub max_steps: u32,
    /// Distance past the end of the turn (in a town: of the last junction
    /// driven through) that completes the drive, metres.
    pub exit_margin_m: f64,
    /// In a town: how many of the route's junctions after the start a drive
    /// goes through (all the route has, if fewer). Unused on the staircase.
    pub junctions: u32,
    /// In a town: which exits of a junction a drive accepts (docs/evaluation.md).
    pub route: RouteMode,
}

/// Which exits of a junction a closed-loop drive in a town accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RouteMode {
    /// Only the exit the expert drew when the data were recorded: another
    /// legal exit ends the drive as a wrong exit.
    Expert,
    /// Any legal exit: the route continues from the street the car took,
    /// as a CARLA car without a command drives. The default: the model is
    /// never told the route.
    #[default]
    Free,
}

impl RouteMode {
    /// The name used in configs and reports.
    pub fn name(self) -> &'static str {
        match self {
            RouteMode::Expert => "expert",
            RouteMode::Free => "free",
        }
    }
}

impl Default for DriveConfig {
    fn default() -> Self {
        DriveConfig {
            max_steps: 200,
            exit_margin_m: 15.0,
            junctions: 3,
            route: RouteMode::Free,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A bad junction count is refused in one line naming the file and the field.
    #[test]
    fn a_bad_junction_count_names_the_file_and_the_field() {
        let quick = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/quick/eval.toml");
        let text = std::fs::read_to_string(quick).unwrap();
        assert!(text.contains("\njunctions = 3\n"));
        let path = Path::new("bad-eval.toml");
        EvalConfig::parse(&text, path).unwrap();
        for bad in ["junctions = 0", "junctions = 21"] {
            let err = EvalConfig::parse(&text.replace("junctions = 3", bad), path)
                .unwrap_err()
                .to_string();
            assert!(!err.contains('\n'), "{err}");
            assert!(err.contains("bad-eval.toml"), "{err}");
            assert!(err.contains("closed_loop.drive.junctions"), "{err}");
        }
        // Left out, it takes the documented default.
        let default = EvalConfig::parse(&text.replace("junctions = 3\n", ""), path).unwrap();
        assert_eq!(default.closed_loop.drive.junctions, 3);
    }
}
