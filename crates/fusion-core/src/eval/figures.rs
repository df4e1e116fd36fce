//! The evaluation's figures and their CSV data (docs/evaluation.md):
//! reconstructions, closed-loop trajectories and multiplier traces.

use std::path::Path;

use fusion_sim::sim::{road_of, town_of};
use fusion_sim::town::{RoadPiece, Route};
use fusion_sim::track::Segment;
use fusion_sim::track::Turn;
use fusion_sim::{SimConfig, Weather};

use super::artifacts::{sim_config, Head, TestSet};
use super::closed_loop::DriveResult;
use super::metrics::std_dev;
use plotters::prelude::*;

use super::plots::{self, DriveView, Panel, Series};
use super::predict::Predictions;
use super::report::{sig3, Catalogue, TracePanel, Traces};
use super::tables::Table;
use crate::config::eval::{EvalConfig, Sensors};
use crate::data::palette::tag_colour;
use crate::data::{Dataset, LabelRemap};
use crate::error::{Error, Result};

/// Colour of training class `c`: CARLA's colour of its first tag.
pub fn class_colours(remap: &LabelRemap) -> Vec<[u8; 3]> {
    let tags = remap.tag_set();
    (0..remap.class_count())
        .map(|c| {
            (0..tags.tag_count())
                .find(|&t| remap.class_of(t) == c as u8)
                .map_or([0, 0, 0], |t| tag_colour(tags, t))
        })
        .collect()
}

pub fn colourise(classes: &[u8], colours: &[[u8; 3]]) -> Vec<u8> {
    classes
        .iter()
        .flat_map(|&c| colours.get(c as usize).copied().unwrap_or([255, 255, 255]))
        .collect()
}

/// Frames of episode `e` of `ds` that lie in its turn, from the recorded poses.
fn turn_frames(ds: &Dataset, e: usize, sim: &SimConfig) -> Option<(usize, usize)> {
    let sc = ds.info().episodes[e].scenario.as_ref()?;
    let turn_s = sc.turn_start_s?;
    let track = road_of(sim, sc.start.world_seed, sc.start.track_length_m);
    let seg = &track.segments[track.segment_index_at(turn_s + 0.1)];
    let frames: Vec<usize> = ds.episodes()[e]
        .measurements()
        .iter()
        .enumerate()
        .filter_map(|(i, m)| {
            let l = track.locate([m.pose.x as f64, m.pose.y as f64], Some(turn_s), 100.0)?;
            (l.s >= seg.s0 && l.s <= seg.end_s()).then_some(i)
        })
        .collect();
    Some((*frames.first()?, *frames.last()?))
}

/// Sample index range of episode `e` in a test set (samples are in episode order).
fn episode_range(ds: &Dataset, e: usize) -> std::ops::Range<usize> {
    let start: usize = ds.episodes()[..e].iter().map(|ep| ep.len()).sum();
    start..start + ds.episodes()[e].len()
}

pub fn trajectory_figure(
    path: &Path,
    set: &TestSet,
    sim: &SimConfig,
    results: &[DriveResult],
    video: u32,
    model: &str,
    sensors: Sensors,
) -> Result<()> {
    let junction_half = sim.town.junction_half_size(&sim.track);
    let tracks: Vec<(Route, Vec<Segment>, (f64, f64))> = results
        .iter()
        .enumerate()
        .filter_map(|(e, r)| {
            let sc = set.dataset.info().episodes[e].scenario.as_ref()?;
            let (town, recorded) = town_of(sim, sc.start.world_seed, sc.start.track_length_m);
            // The route as driven: the recorded one, or where the car took another exit.
            let route = r.route_taken.clone().unwrap_or(recorded);
            let start = sc.start.start_s;
            // The drive's goal: past its turn and the junctions it had to go through.
            let last_junction = route
                .junctions
                .iter()
                .filter(|j| j.s_entry >= start)
                .take(r.junctions as usize)
                .map(|j| j.s_exit)
                .last();
            let end = (sc.turn_start_s.unwrap_or(start) + 60.0)
                .max(last_junction.map_or(0.0, |s| s + 30.0))
                .min(route.track.length());
            let streets = town.map_or_else(Vec::new, |t| {
                t.pieces
                    .iter()
                    .filter_map(|p| match p {
                        RoadPiece::Street(seg) => Some(*seg),
                        RoadPiece::Junction(_) => None,
                    })
                    .collect()
            });
            Some((route, streets, (start, end)))
        })
        .collect();
    let views: Vec<DriveView<'_>> = tracks
        .iter()
        .zip(results)
        .enumerate()
        .map(|(e, ((route, streets, range), r))| DriveView {
            title: format!(
                "{} {} {}",
                set.dataset.episode(e).id(),
                match r.turn {
                    Some(Turn::Left) => "left",
                    Some(Turn::Right) => "right",
                    None => "",
                },
                {
                    // Exits other than the expert's, accepted with `route = "free"`.
                    let other = match r.off_plan_exits {
                        0 => String::new(),
                        n => format!(", {n} other exit{}", if n == 1 { "" } else { "s" }),
                    };
                    let verdict = if r.success {
                        "ok"
                    } else if r.wrong_exit {
                        "WRONG EXIT"
                    } else {
                        "FAIL"
                    };
                    match r.junctions {
                        0 => verdict.to_string(),
                        n => format!("{verdict} ({}/{n}{other})", r.junctions_passed),
                    }
                }
            ),
            track: &route.track,
            s_range: *range,
            junctions: route
                .junctions
                .iter()
                .filter(|j| j.s_exit >= range.0 && j.s_entry <= range.1)
                .map(|j| j.centre)
                .collect(),
            junction_half,
            streets: streets.clone(),
            trajectory: &r.trajectory,
            success: r.success,
        })
        .collect();
    let title = format!(
        "video {video}: {model}, {}, {}",
        set.weather.name(),
        sensors.label()
    );
    plots::trajectories(path, &title, &views, 4)
}

pub fn multiplier_traces(
    cfg: &EvalConfig,
    name: &str,
    heads: &[Head],
    sets: &[TestSet],
    preds: &Predictions,
    out: &Path,
    notes: &mut Vec<String>,
) -> Result<Option<Traces>> {
    let entry = cfg
        .models
        .iter()
        .position(|m| m.name == name)
        .expect("validated");
    let seed = heads
        .iter()
        .find(|h| h.entry == entry)
        .map(|h| h.seed)
        .expect("loaded");
    let Some(clear) = sets.iter().position(|s| s.weather == Weather::ClearNoon) else {
        notes.push("no ClearNoon test set: multiplier traces skipped".into());
        return Ok(None);
    };
    let ds = &sets[clear].dataset;
    let Some(sim) = sim_config(ds) else {
        notes.push(
            "test set not recorded by the built-in simulator: multiplier traces skipped".into(),
        );
        return Ok(None);
    };
    let Some(e) = (0..ds.episodes().len()).find(|&e| {
        ds.info().episodes[e].scenario.as_ref().and_then(|s| s.turn) == Some(Turn::Left)
    }) else {
        notes.push("no left-turn test episode: multiplier traces skipped".into());
        return Ok(None);
    };
    let episode = ds.episode(e).id().to_string();
    let turn = turn_frames(ds, e, &sim).unwrap_or((0, ds.episode(e).len().saturating_sub(1)));
    let mut panels_spec = vec![
        (clear, Sensors::Both),
        (clear, Sensors::DepthOnly),
        (clear, Sensors::RgbOnly),
    ];
    if let Some(rain) = sets
        .iter()
        .position(|s| s.weather == Weather::MidRainSunset)
    {
        // The same drive in the other weather: find the episode by id.
        if sets[rain]
            .dataset
            .episodes()
            .iter()
            .any(|ep| ep.id() == episode)
        {
            panels_spec.push((rain, Sensors::Both));
        }
    }
    let mut csv = Table::new(
        "multipliers.csv",
        &["weather", "sensors", "frame", "m_d", "m_e"],
    )?;
    let mut panels = Vec::new();
    let mut figure = Vec::new();
    for (si, sensors) in panels_spec {
        let Some((_, Some(mult), _)) = preds.get(&(entry, seed, si, sensors)) else {
            continue;
        };
        let set = &sets[si];
        let ep = (0..set.dataset.episodes().len())
            .find(|&k| set.dataset.episode(k).id() == episode)
            .expect("checked");
        let range = episode_range(&set.dataset, ep);
        let frames: Vec<u32> = set
            .dataset
            .episode(ep)
            .measurements()
            .iter()
            .map(|m| m.frame)
            .collect();
        let values = &mult[range];
        for (f, m) in frames.iter().zip(values) {
            csv.row(&[
                set.weather.name().to_string(),
                sensors.name().to_string(),
                f.to_string(),
                m[0].to_string(),
                m[1].to_string(),
            ])?;
        }
        let in_turn: Vec<[f64; 2]> = values[turn.0..=turn.1.min(values.len() - 1)].to_vec();
        let md: Vec<f64> = in_turn.iter().map(|m| m[0]).collect();
        let me: Vec<f64> = in_turn.iter().map(|m| m[1]).collect();
        panels.push(TracePanel {
            weather: set.weather.name().into(),
            sensors: sensors.name().into(),
            std_md: std_dev(&md),
            std_me: std_dev(&me),
            mean_md: md.iter().sum::<f64>() / md.len().max(1) as f64,
            mean_me: me.iter().sum::<f64>() / me.len().max(1) as f64,
        });
        let series = |k: usize, label: &str, colour| Series {
            name: label.into(),
            points: frames
                .iter()
                .zip(values)
                .map(|(&f, m)| (f as f64, m[k]))
                .collect(),
            colour,
        };
        figure.push(Panel {
            title: format!("{}, {}", set.weather.name(), sensors.label()),
            x_label: "frame".into(),
            y_label: "multiplier".into(),
            y_range: (-1.05, 1.05),
            highlight: Some((
                frames[turn.0] as f64,
                frames[turn.1.min(frames.len() - 1)] as f64,
            )),
            series: vec![
                series(0, "M_D (depth)", plots::BLUE),
                series(1, "M_E (RGB)", plots::ORANGE),
            ],
        });
    }
    csv.write(out)?;
    plots::line_panels(&out.join("multipliers.png"), &figure, 2)?;
    Ok(Some(Traces {
        model: name.into(),
        episode,
        turn_frames: (
            frames_of(&sets[clear].dataset, e, turn.0),
            frames_of(&sets[clear].dataset, e, turn.1),
        ),
        panels,
    }))
}

/// Recorded frame number of sample `i` of episode `e`.
fn frames_of(ds: &Dataset, e: usize, i: usize) -> u32 {
    ds.episode(e).measurements().get(i).map_or(0, |m| m.frame)
}

/// Heatmap of the failure catalogue (`catalogue.png`): failures x (reference,
/// models), colour = log10 of the Huber loss, the value printed in each cell.
pub fn catalogue_heatmap(this: &Catalogue, path: &Path) -> Result<()> {
    let cols = this.models.len() + 1;
    let (label_w, head_h, cell_w, cell_h) = (190u32, 60u32, 118u32, 26u32);
    let w = label_w + cell_w * cols as u32 + 10;
    let h = head_h + cell_h * this.rows.len() as u32 + 40;
    let values: Vec<f64> = this
        .rows
        .iter()
        .flat_map(|r| r.cells.iter().map(|c| c.mean_e3).chain(r.reference_e3))
        .filter(|v| *v > 0.0 && v.is_finite())
        .collect();
    let lo = values.iter().cloned().fold(f64::INFINITY, f64::min).log10();
    let hi = values
        .iter()
        .cloned()
        .fold(f64::NEG_INFINITY, f64::max)
        .log10();
    let span = (hi - lo).max(1e-9);
    let colour = |v: f64| -> RGBColor {
        // Viridis-like ramp from dark blue (low loss) to yellow (high).
        let t = ((v.log10() - lo) / span).clamp(0.0, 1.0);
        let stops = [
            (68.0, 1.0, 84.0),
            (59.0, 82.0, 139.0),
            (33.0, 145.0, 140.0),
            (94.0, 201.0, 98.0),
            (253.0, 231.0, 37.0),
        ];
        let x = t * (stops.len() - 1) as f64;
        let i = (x.floor() as usize).min(stops.len() - 2);
        let f = x - i as f64;
        let (a, b) = (stops[i], stops[i + 1]);
        RGBColor(
            (a.0 + (b.0 - a.0) * f) as u8,
            (a.1 + (b.1 - a.1) * f) as u8,
            (a.2 + (b.2 - a.2) * f) as u8,
        )
    };
    let err = |e: &dyn std::fmt::Display| Error::Image {
        path: path.into(),
        msg: format!("drawing the figure: {e}"),
    };
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let font = ("sans-serif", 13).into_font();
        let small = ("sans-serif", 12).into_font();
        root.draw(&Text::new(
            format!(
                "Huber x 1e-3 under each failure ({} test set; colour: log scale, dark low, yellow high)",
                this.base_weather
            ),
            (10, 8),
            ("sans-serif", 16).into_font(),
        ))
        .map_err(|e| err(&e))?;
        let mut headers = vec!["best single sensor".to_string()];
        headers.extend(this.models.iter().cloned());
        for (k, name) in headers.iter().enumerate() {
            let x = (label_w + cell_w * k as u32 + 4) as i32;
            // Two lines of at most ~17 characters.
            let (a, b) = split_label(name, 17);
            root.draw(&Text::new(a, (x, 30), small.clone()))
                .map_err(|e| err(&e))?;
            root.draw(&Text::new(b, (x, 44), small.clone()))
                .map_err(|e| err(&e))?;
        }
        for (ri, r) in this.rows.iter().enumerate() {
            let y = (head_h + cell_h * ri as u32) as i32;
            root.draw(&Text::new(r.failure.clone(), (8, y + 7), font.clone()))
                .map_err(|e| err(&e))?;
            let mut vals = vec![r.reference_e3];
            vals.extend(r.cells.iter().map(|c| Some(c.mean_e3)));
            for (k, v) in vals.iter().enumerate() {
                let x = (label_w + cell_w * k as u32) as i32;
                let rect = [(x, y), (x + cell_w as i32 - 2, y + cell_h as i32 - 2)];
                let (fill, text_colour) = match v {
                    Some(v) if *v > 0.0 && v.is_finite() => {
                        let c = colour(*v);
                        let light = u32::from(c.0) + u32::from(c.1) + u32::from(c.2) > 420;
                        (c, if light { BLACK } else { WHITE })
                    }
                    _ => (RGBColor(230, 230, 230), BLACK),
                };
                root.draw(&Rectangle::new(rect, fill.filled()))
                    .map_err(|e| err(&e))?;
                let label = v.map_or("-".into(), sig3);
                root.draw(&Text::new(
                    label,
                    (x + 8, y + 6),
                    font.clone().color(&text_colour),
                ))
                .map_err(|e| err(&e))?;
            }
        }
        root.present().map_err(|e| err(&e))?;
    }
    super::plots::write_png(path, w, h, buf)
}

/// Splits `s` at a space near `max` characters into two lines.
fn split_label(s: &str, max: usize) -> (String, String) {
    if s.chars().count() <= max {
        return (s.into(), String::new());
    }
    let cut = s[..s.char_indices().nth(max).map_or(s.len(), |c| c.0)]
        .rfind(' ')
        .unwrap_or(max.min(s.len()));
    (s[..cut].trim().into(), s[cut..].trim().into())
}

#[cfg(test)]
mod catalogue_tests {
    use super::*;

    #[test]
    fn labels_split_at_a_space() {
        assert_eq!(
            split_label("conditional S=16", 17),
            ("conditional S=16".into(), String::new())
        );
        assert_eq!(
            split_label("conditional, blank RGB", 17),
            ("conditional,".into(), "blank RGB".into())
        );
    }
}
