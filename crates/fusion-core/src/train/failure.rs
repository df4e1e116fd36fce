//! Sensor-failure injection for fusion training (paper, section "Method"):
//! 30% of samples get a blank depth map, 30% an RGB failure, 40% both sensors
//! correct; at least one sensor is always correct. An RGB failure is either a
//! random non-matching training image ("swap", the paper's model of a
//! segmentation that fails in unseen weather) or a blank image ("blank", the
//! sensor gives no image); `p_swap` splits the two.
//!
//! One [`SensorCondition`] is drawn per sample and epoch from the training
//! `fusion_sim::Rng`, so a run is reproducible from its seed.

use std::collections::BTreeMap;

use fusion_sim::Rng;
use serde::{Deserialize, Serialize};

use super::corruption::Corruption;
use crate::error::{Error, Result};

/// An RGB failure kind (TOML `rgb_failure_kinds`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RgbFailureKind {
    /// A random other training sample's RGB image.
    Swap,
    /// An all-zero RGB image.
    Blank,
}

/// What the fusion head sees for one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SensorCondition {
    /// Both sensors correct.
    Both,
    /// Depth map blanked (zeros); RGB correct.
    DepthBlank,
    /// RGB of sample `j != i`; depth correct.
    RgbSwapped(usize),
    /// RGB blanked (zeros); depth correct.
    RgbBlank,
    /// One sensor corrupted by a generic [`Corruption`], the other correct.
    Corrupt(Corruption),
}

/// Failure-injection settings (TOML `[failure]`); defaults are the paper's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FailureConfig {
    /// Probability of a blank depth map.
    pub p_depth_blank: f64,
    /// Probability of an RGB failure. `p_depth_blank + p_rgb_fail <= 1`; the
    /// rest of the samples have both sensors correct.
    pub p_rgb_fail: f64,
    /// RGB failure kinds in use (non-empty when `p_rgb_fail > 0`).
    pub rgb_failure_kinds: Vec<RgbFailureKind>,
    /// With both kinds in use: probability that an RGB failure is a swap
    /// rather than a blank.
    pub p_swap: f64,
    /// Generic corruptions (issue 13) and the probability of each; all
    /// probabilities together sum to at most 1. Empty: the paper's injection.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub corruptions: BTreeMap<Corruption, f64>,
    /// Draws of each corruption precomputed per sample (the frozen seg
    /// encoder sees every corrupted image once; training picks one of them).
    #[serde(skip_serializing_if = "is_default_variants")]
    pub corruption_variants: usize,
    /// Seed of the corruption draws, independent of the training seed, so
    /// that every seed and config with the same corruptions shares one bank
    /// of corrupted rows (`crate::features::store`).
    #[serde(skip_serializing_if = "is_default_corruption_seed")]
    pub corruption_seed: u64,
}

/// Default of `corruption_seed` (a documented choice: any value is as good).
pub const DEFAULT_CORRUPTION_SEED: u64 = 13;

fn is_default_corruption_seed(v: &u64) -> bool {
    *v == DEFAULT_CORRUPTION_SEED
}

/// Default of `corruption_variants`.
pub const DEFAULT_VARIANTS: usize = 2;

fn is_default_variants(v: &usize) -> bool {
    *v == DEFAULT_VARIANTS
}

impl Default for FailureConfig {
    fn default() -> Self {
        Self {
            p_depth_blank: 0.3,
            p_rgb_fail: 0.3,
            rgb_failure_kinds: vec![RgbFailureKind::Swap, RgbFailureKind::Blank],
            p_swap: 0.5,
            corruptions: BTreeMap::new(),
            corruption_variants: DEFAULT_VARIANTS,
            corruption_seed: DEFAULT_CORRUPTION_SEED,
        }
    }
}

fn config_err(field: &str, msg: String) -> Error {
    Error::Setting {
        field: format!("failure.{field}"),
        msg,
    }
}

impl FailureConfig {
    /// Checks every probability is in [0, 1], that they sum to at most 1 and
    /// that the kinds are usable; the error names the field.
    pub fn validate(&self) -> Result<()> {
        for (field, p) in [
            ("p_depth_blank", self.p_depth_blank),
            ("p_rgb_fail", self.p_rgb_fail),
            ("p_swap", self.p_swap),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(config_err(
                    field,
                    format!("probability must be in [0, 1], got {p}"),
                ));
            }
        }
        let sum = self.p_depth_blank + self.p_rgb_fail;
        if sum > 1.0 + 1e-12 {
            return Err(config_err(
                "p_rgb_fail",
                format!(
                    "p_depth_blank ({}) + p_rgb_fail ({}) = {sum} exceeds 1",
                    self.p_depth_blank, self.p_rgb_fail
                ),
            ));
        }
        for (kind, &p) in &self.corruptions {
            if !(0.0..=1.0).contains(&p) {
                return Err(config_err(
                    &format!("corruptions.{}", kind.name()),
                    format!("probability must be in [0, 1], got {p}"),
                ));
            }
        }
        let corrupt: f64 = self.corruptions.values().sum();
        if self.p_depth_blank + self.p_rgb_fail + corrupt > 1.0 + 1e-12 {
            return Err(config_err(
                "corruptions",
                format!(
                    "p_depth_blank ({}) + p_rgb_fail ({}) + the corruptions ({corrupt}) = {} exceeds 1",
                    self.p_depth_blank,
                    self.p_rgb_fail,
                    self.p_depth_blank + self.p_rgb_fail + corrupt
                ),
            ));
        }
        if self.corruption_variants == 0 {
            return Err(config_err(
                "corruption_variants",
                "must be at least 1".into(),
            ));
        }
        let kinds = &self.rgb_failure_kinds;
        if self.p_rgb_fail > 0.0 && kinds.is_empty() {
            return Err(config_err(
                "rgb_failure_kinds",
                "must list \"swap\" and/or \"blank\" when p_rgb_fail > 0".into(),
            ));
        }
        if kinds.len() > 2 || (kinds.len() == 2 && kinds[0] == kinds[1]) {
            return Err(config_err(
                "rgb_failure_kinds",
                format!("each kind at most once, got {kinds:?}"),
            ));
        }
        Ok(())
    }

    fn has(&self, k: RgbFailureKind) -> bool {
        self.rgb_failure_kinds.contains(&k)
    }
}

/// A validated [`FailureConfig`] that draws conditions.
#[derive(Debug, Clone)]
pub struct FailureInjector {
    cfg: FailureConfig,
}

impl FailureInjector {
    pub fn new(cfg: FailureConfig) -> Result<Self> {
        cfg.validate()?;
        Ok(Self { cfg })
    }

    pub fn config(&self) -> &FailureConfig {
        &self.cfg
    }

    /// The condition of sample `i` of a training set of `n` samples. Draws one
    /// uniform, plus one for the RGB failure kind when both kinds are in use,
    /// plus one for the swap partner. A swap needs `n >= 2`.
    pub fn draw(&self, rng: &mut Rng, i: usize, n: usize) -> Result<SensorCondition> {
        if i >= n {
            return Err(Error::mismatch(format!(
                "failure injection: sample {i} out of range for {n} samples"
            )));
        }
        let u = rng.uniform();
        if u < self.cfg.p_depth_blank {
            return Ok(SensorCondition::DepthBlank);
        }
        let rgb_end = self.cfg.p_depth_blank + self.cfg.p_rgb_fail;
        if u >= rgb_end {
            // The corruptions follow the paper's kinds on the same draw, so a
            // config without them draws exactly as before.
            let mut edge = rgb_end;
            for (&kind, &p) in &self.cfg.corruptions {
                edge += p;
                if u < edge {
                    return Ok(SensorCondition::Corrupt(kind));
                }
            }
            return Ok(SensorCondition::Both);
        }
        let swap = match (
            self.cfg.has(RgbFailureKind::Swap),
            self.cfg.has(RgbFailureKind::Blank),
        ) {
            (true, true) => rng.chance(self.cfg.p_swap),
            (swap, _) => swap,
        };
        if !swap {
            return Ok(SensorCondition::RgbBlank);
        }
        if n < 2 {
            return Err(Error::mismatch(
                "failure injection: an RGB swap needs at least 2 training samples",
            ));
        }
        // Uniform over the n - 1 other samples.
        let j = rng.below(n - 1);
        Ok(SensorCondition::RgbSwapped(if j >= i { j + 1 } else { j }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proportions_match_the_config_over_100k_draws() {
        let inj = FailureInjector::new(FailureConfig::default()).unwrap();
        let mut rng = Rng::new(2024);
        let n = 1000;
        let draws = 100_000;
        let mut counts = [0usize; 4];
        for k in 0..draws {
            let i = k % n;
            match inj.draw(&mut rng, i, n).unwrap() {
                SensorCondition::Both => counts[0] += 1,
                SensorCondition::DepthBlank => counts[1] += 1,
                SensorCondition::RgbSwapped(j) => {
                    assert_ne!(j, i);
                    assert!(j < n);
                    counts[2] += 1
                }
                SensorCondition::RgbBlank => counts[3] += 1,
                SensorCondition::Corrupt(k) => panic!("no corruption configured, got {k:?}"),
            }
        }
        let frac = counts.map(|c| c as f64 / draws as f64);
        for (got, want) in frac.iter().zip([0.4, 0.3, 0.15, 0.15]) {
            assert!((got - want).abs() < 0.01, "{frac:?}");
        }
    }

    #[test]
    fn swaps_never_pick_the_sample_itself_and_reach_every_other() {
        let cfg = FailureConfig {
            p_depth_blank: 0.0,
            p_rgb_fail: 1.0,
            rgb_failure_kinds: vec![RgbFailureKind::Swap],
            ..Default::default()
        };
        let inj = FailureInjector::new(cfg).unwrap();
        let mut rng = Rng::new(1);
        for n in [2, 3, 7] {
            for i in 0..n {
                let mut seen = vec![false; n];
                for _ in 0..200 {
                    match inj.draw(&mut rng, i, n).unwrap() {
                        SensorCondition::RgbSwapped(j) => seen[j] = true,
                        c => panic!("unexpected {c:?}"),
                    }
                }
                assert!(!seen[i]);
                assert_eq!(seen.iter().filter(|s| **s).count(), n - 1);
            }
        }
        assert!(inj.draw(&mut rng, 0, 1).is_err());
        assert!(inj.draw(&mut rng, 3, 3).is_err());
    }

    #[test]
    fn same_seed_same_conditions() {
        let inj = FailureInjector::new(FailureConfig::default()).unwrap();
        let run = |seed| {
            let mut rng = Rng::new(seed);
            (0..500)
                .map(|i| inj.draw(&mut rng, i, 500).unwrap())
                .collect::<Vec<_>>()
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }

    #[test]
    fn invalid_probabilities_are_refused_with_the_field_name() {
        let over = FailureConfig {
            p_depth_blank: 0.7,
            p_rgb_fail: 0.5,
            ..Default::default()
        };
        let err = FailureInjector::new(over).unwrap_err().to_string();
        assert!(
            err.contains("exceeds 1") && err.contains("p_rgb_fail"),
            "{err}"
        );
        let neg = FailureConfig {
            p_swap: -0.1,
            ..Default::default()
        };
        let err = neg.validate().unwrap_err().to_string();
        assert!(err.contains("failure.p_swap"), "{err}");
        let none = FailureConfig {
            rgb_failure_kinds: vec![],
            ..Default::default()
        };
        assert!(none.validate().is_err());
        let dup: FailureConfig =
            toml::from_str("rgb_failure_kinds = [\"swap\", \"swap\"]").unwrap();
        assert!(dup.validate().is_err());
        assert!(toml::from_str::<FailureConfig>("p_both = 0.4").is_err());
        let blank_only: FailureConfig = toml::from_str("rgb_failure_kinds = [\"blank\"]").unwrap();
        assert!(blank_only.validate().is_ok());
    }

    #[test]
    fn corruptions_are_drawn_in_proportion_and_checked() {
        let cfg: FailureConfig = toml::from_str(
            "p_depth_blank = 0.2\np_rgb_fail = 0.2\n[corruptions]\nrgb-fog = 0.1\ndepth-holes = 0.3\n",
        )
        .unwrap();
        let inj = FailureInjector::new(cfg.clone()).unwrap();
        let mut rng = Rng::new(7);
        let (mut fog, mut holes, mut both) = (0, 0, 0);
        let draws = 50_000;
        for k in 0..draws {
            match inj.draw(&mut rng, k % 100, 100).unwrap() {
                SensorCondition::Corrupt(Corruption::RgbFog) => fog += 1,
                SensorCondition::Corrupt(Corruption::DepthHoles) => holes += 1,
                SensorCondition::Both => both += 1,
                _ => {}
            }
        }
        for (got, want) in [(fog, 0.1), (holes, 0.3), (both, 0.2)] {
            assert!(
                (got as f64 / draws as f64 - want).abs() < 0.01,
                "{got} {want}"
            );
        }
        let over = FailureConfig {
            corruptions: [(Corruption::RgbNoise, 0.7)].into(),
            ..cfg.clone()
        };
        let err = over.validate().unwrap_err().to_string();
        assert!(
            err.contains("failure.corruptions") && err.contains("exceeds 1"),
            "{err}"
        );
        let neg = FailureConfig {
            corruptions: [(Corruption::RgbBlur, -0.1)].into(),
            ..cfg.clone()
        };
        let err = neg.validate().unwrap_err().to_string();
        assert!(err.contains("failure.corruptions.rgb-blur"), "{err}");
        let err = toml::from_str::<FailureConfig>("[corruptions]\nrgb-rain = 0.1\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("rgb-rain"), "{err}");
        // Without corruptions the draws and the serialised form are the paper's.
        let plain = serde_json::to_string(&FailureConfig::default()).unwrap();
        assert!(!plain.contains("corruption"), "{plain}");
    }
}
