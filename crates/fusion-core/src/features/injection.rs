//! From a drawn [`SensorCondition`] to the bank rows the head sees
//! ([`crate::features::bank`]): the paper's blank and swapped inputs, and the
//! generic corruptions of issue 13, whose corrupted rows were computed once
//! before training, `corruption_variants` draws per (sample, kind).

use fusion_sim::Rng;

use super::bank::{DepthDraw, Pick, RgbDraw, Slot};
use crate::train::corruption::{frozen_frame, Corruption};
use crate::train::failure::{FailureConfig, SensorCondition};

/// Stream of the corruption slots' seeds (`Rng::derive(corruption_seed, 4)`).
pub const STREAM_CORRUPTION: u64 = 4;
/// A frozen depth frame lags the true one by 5-30 frames in training.
pub const FROZEN_LAG: (usize, usize) = (5, 30);

/// The training slots of a failure config and where each kind's variants are.
pub struct TrainingSlots {
    pub rgb: Vec<Slot<RgbDraw>>,
    pub depth: Vec<Slot<DepthDraw>>,
    /// Per configured kind (in config order): its first slot (RGB or depth
    /// table) and the number of variants; `None` for `depth-frozen`.
    index: Vec<(Corruption, Option<usize>)>,
    variants: usize,
}

/// The seed of slot `variant` of corruption `kind`: from `corruption_seed`
/// and the kind alone (not the training seed, nor the other kinds
/// configured), so two configs with the same corruptions draw the same rows.
pub fn slot_seed(corruption_seed: u64, kind: Corruption, variant: usize) -> u64 {
    let k = Corruption::ALL.iter().position(|&c| c == kind).unwrap_or(0) as u64;
    let mut r = Rng::derive(corruption_seed, STREAM_CORRUPTION);
    let base = r.next_u64();
    Rng::derive(base ^ (k << 32 | variant as u64), STREAM_CORRUPTION).next_u64()
}

/// The slots of `cfg`'s corruptions (drawn from `cfg.corruption_seed`) on
/// images of side `side`.
pub fn training_slots(cfg: &FailureConfig, side: usize) -> TrainingSlots {
    let v = cfg.corruption_variants;
    let (mut rgb, mut depth, mut index) = (Vec::new(), Vec::new(), Vec::new());
    for &kind in cfg.corruptions.keys() {
        if kind == Corruption::DepthFrozen {
            index.push((kind, None));
            continue;
        }
        let table_len = if kind.is_rgb() {
            rgb.len()
        } else {
            depth.len()
        };
        index.push((kind, Some(table_len)));
        for variant in 0..v {
            let name = format!("{}#{variant}", kind.name());
            let seed = slot_seed(cfg.corruption_seed, kind, variant);
            if kind.is_rgb() {
                let draw: RgbDraw =
                    Box::new(move |r: &mut Rng| kind.draw_rgb(r, side).expect("an RGB kind"));
                rgb.push(Slot { name, seed, draw });
            } else {
                let draw: DepthDraw = Box::new(move |r: &mut Rng| {
                    kind.draw_depth(r, side).expect("a depth image kind")
                });
                depth.push(Slot { name, seed, draw });
            }
        }
    }
    TrainingSlots {
        rgb,
        depth,
        index,
        variants: v,
    }
}

impl TrainingSlots {
    /// (depth pick, RGB pick) of sample `i` under corruption `kind`, variant
    /// `variant` (for `depth-frozen`: a frame `lag` back). `episode` is the
    /// episode of every sample of the bank.
    pub fn picks(
        &self,
        kind: Corruption,
        variant: usize,
        lag: usize,
        i: usize,
        episode: &[usize],
    ) -> (Pick, Pick) {
        let slot = self
            .index
            .iter()
            .find(|(k, _)| *k == kind)
            .and_then(|(_, s)| *s)
            .map(|first| first + variant.min(self.variants - 1));
        match (slot, kind.is_rgb()) {
            (Some(s), true) => (Pick::Sample(i), Pick::Slot(s, i)),
            (Some(s), false) => (Pick::Slot(s, i), Pick::Sample(i)),
            (None, _) => (Pick::Sample(frozen_frame(episode, i, lag)), Pick::Sample(i)),
        }
    }

    /// The picks of a drawn training condition of bank sample `i`; `swap`
    /// maps a swap partner to its bank sample. Draws the variant (and the
    /// frozen lag) from `rng` only for corruptions.
    pub fn condition_picks(
        &self,
        cond: SensorCondition,
        i: usize,
        swap: impl Fn(usize) -> usize,
        episode: &[usize],
        rng: &mut Rng,
    ) -> (Pick, Pick) {
        match cond {
            SensorCondition::Both => (Pick::Sample(i), Pick::Sample(i)),
            SensorCondition::DepthBlank => (Pick::Blank, Pick::Sample(i)),
            SensorCondition::RgbSwapped(j) => (Pick::Sample(i), Pick::Sample(swap(j))),
            SensorCondition::RgbBlank => (Pick::Sample(i), Pick::Blank),
            SensorCondition::Corrupt(kind) => {
                let variant = rng.below(self.variants);
                let lag = if kind == Corruption::DepthFrozen {
                    FROZEN_LAG.0 + rng.below(FROZEN_LAG.1 - FROZEN_LAG.0 + 1)
                } else {
                    0
                };
                self.picks(kind, variant, lag, i, episode)
            }
        }
    }

    /// The configured kinds, in config order.
    pub fn kinds(&self) -> Vec<Corruption> {
        self.index.iter().map(|(k, _)| *k).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_follow_the_config_and_picks_land_in_them() {
        let cfg: FailureConfig = toml::from_str(
            "corruption_variants = 3\n[corruptions]\nrgb-fog = 0.1\ndepth-holes = 0.1\ndepth-frozen = 0.1\nrgb-blur = 0.1\n",
        )
        .unwrap();
        let slots = training_slots(&cfg, 16);
        // BTreeMap order: rgb-blur, rgb-fog, depth-holes, depth-frozen.
        assert_eq!(slots.rgb.len(), 6);
        assert_eq!(slots.depth.len(), 3);
        assert_eq!(slots.rgb[3].name, "rgb-fog#0");
        let ep = [0, 0, 0, 0, 0, 0, 0, 0, 0, 0];
        assert_eq!(
            slots.picks(Corruption::RgbFog, 2, 0, 7, &ep),
            (Pick::Sample(7), Pick::Slot(5, 7))
        );
        assert_eq!(
            slots.picks(Corruption::DepthHoles, 1, 0, 7, &ep),
            (Pick::Slot(1, 7), Pick::Sample(7))
        );
        assert_eq!(
            slots.picks(Corruption::DepthFrozen, 0, 5, 7, &ep),
            (Pick::Sample(2), Pick::Sample(7))
        );
        // Same corruption seed, same slot seeds, whatever else is configured;
        // another corruption seed, others.
        let fewer: FailureConfig =
            toml::from_str("corruption_variants = 3\n[corruptions]\nrgb-fog = 0.3\n").unwrap();
        let again = training_slots(&fewer, 16);
        assert_eq!(again.rgb[0].name, "rgb-fog#0");
        assert_eq!(slots.rgb[3].seed, again.rgb[0].seed);
        let other = training_slots(
            &FailureConfig {
                corruption_seed: 14,
                ..cfg.clone()
            },
            16,
        );
        assert_ne!(slots.rgb[0].seed, other.rgb[0].seed);
        let all: std::collections::BTreeSet<u64> = slots
            .rgb
            .iter()
            .map(|s| s.seed)
            .chain(slots.depth.iter().map(|s| s.seed))
            .collect();
        assert_eq!(all.len(), 9, "every slot has its own seed");
    }
}
