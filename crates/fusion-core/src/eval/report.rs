//! The evaluation report: one serialisable structure, written as
//! `report.json` and rendered as `report.md`, so both show the same numbers.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use super::closed_loop::DriveSummary;

/// The paper's Table I (Huber loss x 1e-3), by sensor configuration then weather.
pub const PAPER_HUBER_E3: [(&str, &str, f64); 6] = [
    ("both", "ClearNoon", 7.8),
    ("both", "MidRainSunset", 19.1),
    ("depth-only", "ClearNoon", 13.4),
    ("depth-only", "MidRainSunset", 13.8),
    ("rgb-only", "ClearNoon", 15.7),
    ("rgb-only", "MidRainSunset", 32.7),
];

pub fn paper_huber_e3(sensors: &str, weather: &str) -> Option<f64> {
    PAPER_HUBER_E3
        .iter()
        .find(|(s, w, _)| *s == sensors && *w == weather)
        .map(|p| p.2)
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileRef {
    pub path: String,
    pub sha256: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TestSetRef {
    pub path: String,
    pub weather: String,
    pub episodes: usize,
    pub samples: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelRef {
    pub name: String,
    pub mode: String,
    pub seed: u64,
    pub file: FileRef,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Inputs {
    pub seg: FileRef,
    pub depth: FileRef,
    pub test_sets: Vec<TestSetRef>,
    pub models: Vec<ModelRef>,
}

/// One cell of the paper's table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HuberCell {
    pub sensors: String,
    pub weather: String,
    pub samples: usize,
    pub huber_e3: f64,
    pub paper_e3: Option<f64>,
    /// Lowest loss of its weather's column.
    pub best: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HuberTable {
    pub model: String,
    pub cells: Vec<HuberCell>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassIou {
    pub class: String,
    pub iou: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegQuality {
    pub weather: String,
    pub samples: usize,
    pub classes: Vec<ClassIou>,
    pub miou: f64,
    pub pixel_accuracy: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TracePanel {
    pub weather: String,
    pub sensors: String,
    /// Standard deviation of M_D and M_E over the turn's frames.
    pub std_md: f64,
    pub std_me: f64,
    pub mean_md: f64,
    pub mean_me: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Traces {
    pub model: String,
    pub episode: String,
    /// First and last frame of the turn.
    pub turn_frames: (u32, u32),
    pub panels: Vec<TracePanel>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoopCase {
    /// The paper's video number (Table II).
    pub video: u32,
    pub model: String,
    pub weather: String,
    pub sensors: String,
    pub summary: DriveSummary,
    /// What the paper's video shows for this case.
    pub paper: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AblationCell {
    pub weather: String,
    pub sensors: String,
    pub mean_e3: f64,
    /// Standard deviation over seeds (0 with one seed).
    pub std_e3: f64,
    /// A gated head's gate on this cell's samples, mean over seeds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gate: Option<GateShare>,
}

/// What a gated head's gate did on a set of samples: the fractions whose
/// depth / RGB gate fired and that steered the prior.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GateShare {
    pub depth: f64,
    pub rgb: f64,
    pub prior: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AblationRow {
    pub model: String,
    pub mode: String,
    pub seeds: usize,
    pub cells: Vec<AblationCell>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub generator: String,
    pub config_file: String,
    pub inputs: Inputs,
    pub huber: HuberTable,
    pub segmentation: Vec<SegQuality>,
    pub traces: Option<Traces>,
    pub closed_loop: Vec<ClosedLoopCase>,
    pub ablation: Vec<AblationRow>,
    /// Failure catalogue, detection AUROCs and calibration (issue 13).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub catalogue: Option<Catalogue>,
    /// Why a section is missing, if one is.
    pub notes: Vec<String>,
}

/// Decimals that show `v` to three significant digits (at most 6): the
/// Huber losses span 0.01 to 1000 x 1e-3 across profiles and sensors, and a
/// fixed two decimals printed every well-trained quick-profile cell as 0.01
/// or 0.02, hiding which model is better.
pub fn sig_decimals(v: f64) -> usize {
    if v == 0.0 || !v.is_finite() {
        return 2;
    }
    (2 - v.abs().log10().floor() as i64).clamp(0, 6) as usize
}

/// `v` to three significant digits (see [`sig_decimals`]).
pub fn sig3(v: f64) -> String {
    format!("{v:.*}", sig_decimals(v))
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$}"))
}

impl Report {
    /// The Markdown rendering of exactly these numbers.
    pub fn to_markdown(&self) -> String {
        let mut md = String::new();
        let w = &mut md;
        let _ = writeln!(w, "# Evaluation report\n");
        let _ = writeln!(
            w,
            "Made by `{}` from `{}`.\n",
            self.generator, self.config_file
        );

        let _ = writeln!(w, "## Huber loss (x 1e-3), model `{}`\n", self.huber.model);
        let _ = writeln!(w, "The failed sensor's input is zeroed. Ours beside the paper's Table I; **bold** is the best of its weather.\n");
        let weathers = unique(self.huber.cells.iter().map(|c| c.weather.clone()));
        let sensors = unique(self.huber.cells.iter().map(|c| c.sensors.clone()));
        let _ = write!(w, "| functioning sensors |");
        for wt in &weathers {
            let _ = write!(w, " {wt} (ours) | {wt} (paper) |");
        }
        let _ = writeln!(w);
        let _ = writeln!(w, "|---|{}", "---:|".repeat(2 * weathers.len()));
        for s in &sensors {
            let _ = write!(w, "| {s} |");
            for wt in &weathers {
                match self
                    .huber
                    .cells
                    .iter()
                    .find(|c| &c.sensors == s && &c.weather == wt)
                {
                    Some(c) => {
                        let ours = sig3(c.huber_e3);
                        let ours = if c.best { format!("**{ours}**") } else { ours };
                        let _ = write!(w, " {ours} | {} |", opt(c.paper_e3, 1));
                    }
                    None => {
                        let _ = write!(w, " - | - |");
                    }
                }
            }
            let _ = writeln!(w);
        }

        let _ = writeln!(
            w,
            "\n## Segmentation quality (stage 1, trained on ClearNoon)\n"
        );
        if let Some(first) = self.segmentation.first() {
            let _ = write!(w, "| weather | samples | mIoU | pixel acc. |");
            for c in &first.classes {
                let _ = write!(w, " {} |", c.class);
            }
            let _ = writeln!(w);
            let _ = writeln!(
                w,
                "|---|---:|---:|---:|{}",
                "---:|".repeat(first.classes.len())
            );
            for q in &self.segmentation {
                let _ = write!(
                    w,
                    "| {} | {} | {:.3} | {:.3} |",
                    q.weather, q.samples, q.miou, q.pixel_accuracy
                );
                for c in &q.classes {
                    let _ = write!(w, " {} |", opt(c.iou, 3));
                }
                let _ = writeln!(w);
            }
            let _ = writeln!(
                w,
                "\n![RGB, ground truth and reconstruction per weather](reconstruction.png)\n"
            );
        }

        let _ = writeln!(w, "## Multiplier traces\n");
        match &self.traces {
            Some(t) => {
                let _ = writeln!(
                    w,
                    "Model `{}`, test episode {} (a left turn, frames {}-{}). Standard deviation of each multiplier over the turn: a failed sensor's multiplier should stay flat, a working one move.\n",
                    t.model, t.episode, t.turn_frames.0, t.turn_frames.1
                );
                let _ = writeln!(w, "| panel | std M_D | std M_E | mean M_D | mean M_E |");
                let _ = writeln!(w, "|---|---:|---:|---:|---:|");
                for p in &t.panels {
                    let _ = writeln!(
                        w,
                        "| {} / {} | {:.4} | {:.4} | {:.3} | {:.3} |",
                        p.weather, p.sensors, p.std_md, p.std_me, p.mean_md, p.mean_me
                    );
                }
                let _ = writeln!(w, "\n![Multiplier traces](multipliers.png)\n");
            }
            None => {
                let _ = writeln!(w, "Not run (see notes).\n");
            }
        }

        let _ = writeln!(w, "## Closed loop (the paper's videos, measured)\n");
        if self.closed_loop.is_empty() {
            let _ = writeln!(w, "Not run (see notes).\n");
        } else {
            let route = self.closed_loop[0].summary.route;
            let _ = writeln!(w, "Route: `{}` (`closed_loop.drive.route`). Success: through the turn (in a town: through the junctions the drive must pass) without leaving the lane, touching a curb or colliding; on plan: successes that also took every exit the expert drew for the route (what `route = \"expert\"` counts); through: got there at all. Junctions: left by an accepted exit / to go through (expert: only the route's; free: any legal exit, the route continuing from the street taken); other exits: junctions left by a legal exit other than the expert's (the model is never told the route); wrong exits: with `route = \"expert\"`, drives that ended at such an exit (docs/evaluation.md). Collisions: with vehicles / pedestrians; red: stop lines crossed on red.\n", route.name());
            let _ = writeln!(w, "| video | model | weather | sensors | success | on plan | through | junctions | other exits | wrong exits | lane departures | curb contacts | collisions | red | mean abs lateral error (m) | paper |");
            let _ = writeln!(
                w,
                "|---:|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"
            );
            for c in &self.closed_loop {
                let s = &c.summary;
                let _ = writeln!(
                    w,
                    "| {} | {} | {} | {} | {}/{} | {}/{} | {}/{} | {}/{} | {} | {} | {} | {} | {} / {} | {} | {:.2} | {} |",
                    c.video,
                    c.model,
                    c.weather,
                    c.sensors,
                    s.successes,
                    s.drives,
                    s.successes_on_plan,
                    s.drives,
                    s.completions,
                    s.drives,
                    s.junctions_passed,
                    s.junctions,
                    s.off_plan_exits,
                    s.wrong_exits,
                    s.lane_departures,
                    s.curb_contacts,
                    s.vehicle_collisions,
                    s.pedestrian_collisions,
                    s.red_light_violations,
                    s.mean_abs_lateral_m,
                    c.paper
                );
            }
            let _ = writeln!(w, "\nTop-down trajectories: `trajectories-<video>.png`.\n");
        }

        let _ = writeln!(w, "## Ablation (Huber x 1e-3, mean +- std over seeds)\n");
        if let Some(first) = self.ablation.first() {
            let _ = write!(w, "| model | mode | seeds |");
            for c in &first.cells {
                let _ = write!(w, " {} {} |", c.weather, c.sensors);
            }
            let _ = writeln!(w);
            let _ = writeln!(w, "|---|---|---:|{}", "---:|".repeat(first.cells.len()));
            for r in &self.ablation {
                let _ = write!(w, "| {} | {} | {} |", r.model, r.mode, r.seeds);
                for c in &r.cells {
                    // The spread with the mean's decimals, so the two line up.
                    let d = sig_decimals(c.mean_e3);
                    let _ = write!(w, " {:.d$} +- {:.d$} |", c.mean_e3, c.std_e3);
                }
                let _ = writeln!(w);
            }
        }
        let gated: Vec<_> = self
            .ablation
            .iter()
            .flat_map(|r| r.cells.iter().map(move |c| (r, c)))
            .filter_map(|(r, c)| c.gate.map(|g| (r, c, g)))
            .collect();
        if !gated.is_empty() {
            let _ = writeln!(
                w,
                "\n## Health gate on the test sets\n\nThe ablation's cells of every gated head: the fraction of \
                 samples whose depth / RGB gate fired and that steered the prior (both fired and the kept sensor as \
                 far out as its own blank input), mean over seeds. A failed sensor is blanked, so `depth-only` has \
                 RGB gated and `rgb-only` depth gated; in an unseen weather `rgb-only` is a double failure.\n"
            );
            let _ = writeln!(
                w,
                "| model | weather | sensors | depth gated | RGB gated | prior |\n|---|---|---|---:|---:|---:|"
            );
            for (r, c, g) in gated {
                let _ = writeln!(
                    w,
                    "| {} | {} | {} | {:.3} | {:.3} | {:.3} |",
                    r.model, c.weather, c.sensors, g.depth, g.rgb, g.prior
                );
            }
        }

        let _ = writeln!(w, "\n## Inputs\n");
        let _ = writeln!(
            w,
            "- seg: `{}` (sha256 {})",
            self.inputs.seg.path, self.inputs.seg.sha256
        );
        let _ = writeln!(
            w,
            "- depth: `{}` (sha256 {})",
            self.inputs.depth.path, self.inputs.depth.sha256
        );
        for t in &self.inputs.test_sets {
            let _ = writeln!(
                w,
                "- test set `{}`: {}, {} episodes, {} samples",
                t.path, t.weather, t.episodes, t.samples
            );
        }
        for m in &self.inputs.models {
            let _ = writeln!(
                w,
                "- model {} ({}, seed {}): `{}` (sha256 {})",
                m.name, m.mode, m.seed, m.file.path, m.file.sha256
            );
        }
        if let Some(c) = &self.catalogue {
            w.push_str(&c.to_markdown());
        }
        if !self.notes.is_empty() {
            let _ = writeln!(w, "\n## Notes\n");
            for n in &self.notes {
                let _ = writeln!(w, "- {n}");
            }
        }
        md
    }
}

fn unique(items: impl Iterator<Item = String>) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for i in items {
        if !out.contains(&i) {
            out.push(i);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn losses_print_to_three_significant_digits() {
        let cases = [
            (0.0156, "0.0156"),
            (0.01, "0.0100"),
            (7.8, "7.80"),
            (12.48, "12.5"),
            (1372.5, "1372"),
            (0.0, "0.00"),
            (1e-9, "0.000000"),
        ];
        for (v, want) in cases {
            assert_eq!(sig3(v), want, "{v}");
        }
    }
}

// ---------------------------------------------------------------- failure catalogue (issue 13; eval::catalogue computes it)

/// Which camera a failure hits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Sensor {
    Rgb,
    Depth,
}

/// Huber x 1e-3 of the model entries over their seeds under one failure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CatalogueCell {
    pub model: String,
    pub mean_e3: f64,
    pub std_e3: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CatalogueRow {
    pub failure: String,
    pub sensor: Option<Sensor>,
    /// `paper`, `corruption` or `none` (see the module docs).
    pub training: String,
    pub samples: usize,
    /// The best single-sensor model on the working sensor.
    pub reference: Option<String>,
    pub reference_e3: Option<f64>,
    pub cells: Vec<CatalogueCell>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectionRow {
    pub failure: String,
    pub sensor: Sensor,
    pub training: String,
    /// One per `Catalogue::signals` entry.
    pub auroc: Vec<Option<f64>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationCell {
    pub model: String,
    pub weather: String,
    /// `both`, `depth-only`, `rgb-only`, or a catalogue failure.
    pub condition: String,
    pub samples: usize,
    /// Fraction of targets inside the central 50 % / 90 % Laplace interval.
    pub coverage_50: f64,
    pub coverage_90: f64,
    /// Mean predicted scale b (x 1e-3) and mean |error| (x 1e-3): for a
    /// calibrated Laplace, equal.
    pub mean_scale_e3: f64,
    pub mean_abs_error_e3: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Catalogue {
    /// The weather the failures are applied to.
    pub base_weather: String,
    pub models: Vec<String>,
    pub rows: Vec<CatalogueRow>,
    /// `<model>: <signal>` of every head's first seed with a status signal.
    pub signals: Vec<String>,
    pub detection: Vec<DetectionRow>,
    pub calibration: Vec<CalibrationCell>,
    /// Firing rates of every gated head's first seed (health heads with
    /// `gate_false_alarm`), per catalogue row.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub gate: Vec<GateRate>,
}

/// How often a health gate fires on one catalogue row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GateRate {
    pub model: String,
    pub failure: String,
    pub samples: usize,
    /// Fraction of samples whose depth / RGB gate fired (margin above 0).
    pub depth: f64,
    pub rgb: f64,
    /// Fraction of samples that steered the prior: both gates fired and the
    /// sensor the double-failure rule kept scored at least its blank input.
    /// Reports written before the rule have none (read as 0).
    #[serde(default)]
    pub prior: f64,
}

fn opt3(v: Option<f64>) -> String {
    v.map_or("-".into(), sig3)
}

impl Catalogue {
    /// The Markdown sections (catalogue, detection, gate, calibration).
    pub fn to_markdown(&self) -> String {
        let mut md = String::new();
        let w = &mut md;
        let _ = writeln!(
            w,
            "\n## Failure catalogue\n\nHuber x 1e-3, mean +- std over seeds; failures applied to the {} test set \
             (a weather: its own test set). `training`: the failure's counterpart in training \
             (`paper`: blank / swapped; `corruption`: a generic corruption of the same family, \
             only in heads trained with them; `none`). Reference: the best single-sensor model on \
             the sensor that still works. Heatmap: `catalogue.png`.\n",
            self.base_weather
        );
        let _ = write!(w, "| failure | training | reference |");
        for m in &self.models {
            let _ = write!(w, " {m} |");
        }
        let _ = write!(w, "\n|---|---|---:|");
        for _ in &self.models {
            let _ = write!(w, "---:|");
        }
        let _ = writeln!(w);
        for r in &self.rows {
            let _ = write!(
                w,
                "| {} | {} | {} ({}) |",
                r.failure,
                r.training,
                opt3(r.reference_e3),
                r.reference.as_deref().unwrap_or("-")
            );
            for c in &r.cells {
                let _ = write!(w, " {} +- {} |", sig3(c.mean_e3), sig3(c.std_e3));
            }
            let _ = writeln!(w);
        }
        let _ = writeln!(
            w,
            "\n## Failed-sensor detection (AUROC)\n\nScore: distance of the signal from its median on the clean {} \
             samples (the gate margins and the cross-sensor `disagreement`, |steer of the head with depth blanked - \
             steer of the depth net|: the value itself); AUROC of clean (negative) against failed (positive) samples; 0.5 = chance. \
             First seed of each head.\n",
            self.base_weather
        );
        let _ = write!(w, "| failure | training |");
        for sig in &self.signals {
            let _ = write!(w, " {sig} |");
        }
        let _ = write!(w, "\n|---|---|");
        for _ in &self.signals {
            let _ = write!(w, "---:|");
        }
        let _ = writeln!(w);
        for d in &self.detection {
            let best = d
                .auroc
                .iter()
                .flatten()
                .cloned()
                .fold(f64::NEG_INFINITY, f64::max);
            let _ = write!(w, "| {} | {} |", d.failure, d.training);
            for a in &d.auroc {
                let _ = match a {
                    Some(a) if *a == best => write!(w, " **{a:.3}** |"),
                    Some(a) => write!(w, " {a:.3} |"),
                    None => write!(w, " - |"),
                };
            }
            let _ = writeln!(w);
        }
        if !self.gate.is_empty() {
            let _ = writeln!(
                w,
                "\n## Health gate\n\nFraction of samples whose depth / RGB gate fired (score above its threshold: \
                 the input is replaced by the blank one, except that with both fired the double-failure rule keeps \
                 the less anomalous sensor's; first seed of each gated head; its threshold lets a fraction \
                 `gate_false_alarm` of the clean training frames through as false alarms), and of samples that \
                 steered the prior (both fired and the kept sensor as far out as its own blank input: no sensor \
                 to trust, the clean training rows' mean steer). `none`: false alarms on the clean {} test set.\n",
                self.base_weather
            );
            let _ = writeln!(
                w,
                "| model | failure | samples | depth gated | RGB gated | prior |\n|---|---|---:|---:|---:|---:|"
            );
            for g in &self.gate {
                let _ = writeln!(
                    w,
                    "| {} | {} | {} | {:.3} | {:.3} | {:.3} |",
                    g.model, g.failure, g.samples, g.depth, g.rgb, g.prior
                );
            }
        }
        if !self.calibration.is_empty() {
            let _ = writeln!(
                w,
                "\n## Certainty calibration\n\nLaplace intervals of the certainty heads (first seed): \
                 how often the target lies inside the central 50 % and 90 % interval (calibrated: 0.50 \
                 and 0.90), mean predicted scale b and mean |error| (equal for a calibrated Laplace), x 1e-3.\n"
            );
            let _ = writeln!(
                w,
                "| model | weather | condition | coverage 50 % | coverage 90 % | mean b | mean abs error |\n|---|---|---|---:|---:|---:|---:|"
            );
            for c in &self.calibration {
                let _ = writeln!(
                    w,
                    "| {} | {} | {} | {:.3} | {:.3} | {} | {} |",
                    c.model,
                    c.weather,
                    c.condition,
                    c.coverage_50,
                    c.coverage_90,
                    sig3(c.mean_scale_e3),
                    sig3(c.mean_abs_error_e3)
                );
            }
        }
        md
    }
}
