//! Configuration of `datagen`: which datasets to record with the built-in
//! simulator, how large, in which weather.

use std::path::{Path, PathBuf};

use fusion_sim::expert::NoiseConfig;
use fusion_sim::{SimConfig, TagSet, Weather};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The whole `datagen` TOML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatagenConfig {
    /// Master seed: every town, start pose and noise draw derives from it.
    pub seed: u64,
    /// Folder that receives `train/` and one `test-<Weather>/` per test weather.
    pub output: PathBuf,
    /// Numbering of the semantic tags written into the semantic PNGs.
    #[serde(default = "default_tag_set")]
    pub tag_set: TagSet,
    /// Camera, road, vehicle and expert settings.
    #[serde(default)]
    pub sim: SimConfig,
    pub train: TrainSetConfig,
    pub test: TestSetConfig,
}

fn default_tag_set() -> TagSet {
    TagSet::Carla08
}

/// The training set: expert drives with steering noise, anywhere on the road.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSetConfig {
    pub weather: Weather,
    pub episodes: u32,
    pub frames_per_episode: u32,
    /// Largest start offset from the lane centre, metres (drawn uniformly).
    #[serde(default = "default_start_offset")]
    pub start_offset_max_m: f64,
    /// Episodes of a second training set, `<output>/train-fusion/`, drawn like
    /// the training episodes but in other towns: the fusion heads are fitted
    /// on it, on features of frozen producers that never saw it (0: none).
    #[serde(default)]
    pub fusion_episodes: u32,
    #[serde(default)]
    pub noise: NoiseConfig,
}

fn default_start_offset() -> f64 {
    0.4
}

/// The test sets: noise-free expert drives that start shortly before a
/// turn, alternating left and right; the same drives in every weather.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestSetConfig {
    pub weathers: Vec<Weather>,
    pub episodes: u32,
    pub frames_per_episode: u32,
    /// How far before the turn an episode starts, metres.
    #[serde(default = "default_lead_in")]
    pub lead_in_m: f64,
    /// In the town: the recorded route goes on through at least this many
    /// junctions after the start, for the closed loop (the recorded frames
    /// stay `frames_per_episode`). Unused on the staircase, which has none.
    #[serde(default = "default_route_junctions")]
    pub route_junctions: u32,
}

fn default_lead_in() -> f64 {
    30.0
}

fn default_route_junctions() -> u32 {
    3
}

impl DatagenConfig {
    pub fn load(path: impl AsRef<Path>) -> Result<DatagenConfig> {
        let path = path.as_ref();
        super::load_checked(path, |c: &Self| c.validate(path))
    }

    /// Parses `text` (read from `path`) like [`load`](Self::load).
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        super::parse_checked(text, path, |c: &Self| c.validate(path))
    }

    /// Range checks the types cannot express; errors name `path` and the field.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let field = |name: &str, msg: String| Error::field(path, None, name, msg);
        if self.output.as_os_str().is_empty() {
            return Err(field("output", "must not be empty".into()));
        }
        for (name, v) in [
            ("train.episodes", self.train.episodes),
            ("train.frames_per_episode", self.train.frames_per_episode),
            ("test.episodes", self.test.episodes),
            ("test.frames_per_episode", self.test.frames_per_episode),
        ] {
            if v == 0 {
                return Err(field(name, "must be at least 1".into()));
            }
            if v > 1_000_000 {
                return Err(field(name, format!("{v} is more than 1000000")));
            }
        }
        for (name, v) in [
            ("sim.camera.width", self.sim.camera.width),
            ("sim.camera.height", self.sim.camera.height),
        ] {
            super::limits::check_size(path, name, v as usize, super::limits::MAX_SIDE)?;
        }
        if !(self.train.start_offset_max_m >= 0.0 && self.train.start_offset_max_m < 1.5) {
            return Err(field(
                "train.start_offset_max_m",
                format!(
                    "must be in [0, 1.5) m, got {}",
                    self.train.start_offset_max_m
                ),
            ));
        }
        if !(self.test.lead_in_m > 0.0 && self.test.lead_in_m <= 200.0) {
            return Err(field(
                "test.lead_in_m",
                format!("must be in (0, 200] m, got {}", self.test.lead_in_m),
            ));
        }
        if !(1..=20).contains(&self.test.route_junctions) {
            return Err(field(
                "test.route_junctions",
                format!("must be in 1..=20, got {}", self.test.route_junctions),
            ));
        }
        if self.test.weathers.is_empty() {
            return Err(field("test.weathers", "needs at least one weather".into()));
        }
        let mut seen = self.test.weathers.clone();
        seen.sort();
        seen.dedup();
        if seen.len() != self.test.weathers.len() {
            return Err(field("test.weathers", "lists a weather twice".into()));
        }
        self.train
            .noise
            .validate()
            .map_err(|m| field("train.noise", m))?;
        self.sim.validate().map_err(|m| {
            let (name, msg) = m.split_once(' ').unwrap_or(("sim", &m));
            field(&format!("sim.{name}"), msg.to_string())
        })?;
        Ok(())
    }

    /// Folder of the training set.
    pub fn train_dir(&self) -> PathBuf {
        self.output.join("train")
    }

    /// Folder of the held-out training set of the fusion heads.
    pub fn train_fusion_dir(&self) -> PathBuf {
        self.output.join("train-fusion")
    }

    /// Folder of the test set in `weather`.
    pub fn test_dir(&self, weather: Weather) -> PathBuf {
        self.output.join(format!("test-{}", weather.name()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
seed = 1
output = "out"
[train]
weather = "ClearNoon"
episodes = 2
frames_per_episode = 10
[test]
weathers = ["ClearNoon", "MidRainSunset"]
episodes = 2
frames_per_episode = 10
"#;

    fn parse(text: &str) -> Result<DatagenConfig> {
        let path = Path::new("datagen.toml");
        DatagenConfig::parse(text, path)
    }

    #[test]
    fn minimal_config_takes_defaults_and_round_trips() {
        let cfg = parse(MINIMAL).unwrap();
        assert_eq!(cfg.tag_set, TagSet::Carla08);
        assert_eq!(cfg.sim, SimConfig::default());
        let again: DatagenConfig = toml::from_str(&toml::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(again, cfg);
        assert_eq!(
            cfg.test_dir(Weather::MidRainSunset),
            Path::new("out/test-MidRainSunset")
        );
    }

    /// `TrafficConfig::shipped_town`, which tests and benches drive in, is
    /// what the shipped quick and paper profiles record with.
    #[test]
    fn the_shipped_profiles_record_in_the_shipped_towns_traffic() {
        for profile in ["quick", "paper"] {
            let path = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../../configs")
                .join(profile)
                .join("datagen.toml");
            let cfg = DatagenConfig::load(&path).unwrap();
            assert_eq!(
                cfg.sim.traffic,
                fusion_sim::traffic::TrafficConfig::shipped_town(),
                "{profile}"
            );
        }
    }

    #[test]
    fn bad_values_name_the_field() {
        let unknown_weather = MINIMAL.replace("\"MidRainSunset\"", "\"Drizzle\"");
        let msg = parse(&unknown_weather).unwrap_err().to_string();
        assert!(
            msg.contains("datagen.toml line") && msg.contains("Drizzle"),
            "{msg}"
        );

        let zero = MINIMAL.replace(
            "episodes = 2\nframes_per_episode = 10\n[test]",
            "episodes = 0\nframes_per_episode = 10\n[test]",
        );
        let msg = parse(&zero).unwrap_err().to_string();
        assert!(msg.contains("\"train.episodes\""), "{msg}");

        let negative = MINIMAL.replace(
            "frames_per_episode = 10\n[test]",
            "frames_per_episode = -3\n[test]",
        );
        let msg = parse(&negative).unwrap_err().to_string();
        assert!(msg.contains("field \"train.frames_per_episode\""), "{msg}");

        let unknown_key = MINIMAL.replace("[test]", "[test]\nlead_in = 3");
        let msg = parse(&unknown_key).unwrap_err().to_string();
        assert!(msg.contains("lead_in"), "{msg}");

        let bad_sim = format!("{MINIMAL}\n[sim.track]\nlane_width = -1.0\n");
        let msg = parse(&bad_sim).unwrap_err().to_string();
        assert!(msg.contains("sim.track.lane_width"), "{msg}");
    }

    #[test]
    fn world_and_expert_kinds_are_keys_and_bad_ones_name_the_field() {
        let town =
            format!("{MINIMAL}\n[sim]\nworld = \"town\"\n[sim.expert]\nkind = \"autopilot\"\n");
        let cfg = parse(&town).unwrap();
        assert_eq!(cfg.sim.world, fusion_sim::WorldKind::Town);
        assert_eq!(
            cfg.sim.expert.kind,
            fusion_sim::expert::ExpertKind::Autopilot
        );
        let again: DatagenConfig = toml::from_str(&toml::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(again, cfg);

        let msg = parse(&town.replace("\"town\"", "\"Town07\""))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("datagen.toml line") && msg.contains("Town07"),
            "{msg}"
        );
        let msg = parse(&town.replace("\"autopilot\"", "\"carla\""))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("datagen.toml line") && msg.contains("carla"),
            "{msg}"
        );

        let tiny = format!("{town}\n[sim.town]\nblocks_x = 1\nblocks_y = 1\n");
        let msg = parse(&tiny).unwrap_err().to_string();
        assert!(
            msg.contains("sim.town.blocks_x") && msg.contains("no junction"),
            "{msg}"
        );
        eprintln!("{msg}");
    }
}
