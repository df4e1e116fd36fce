//! Figures of the evaluation report, drawn with plotters into an RGB
//! buffer and written as PNG atomically.

use std::path::Path;

use fusion_sim::track::{Segment, Track};
use plotters::prelude::*;

use crate::error::{Error, Result};

/// One curve of a line chart.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub colour: RGBColor,
}

/// One chart of a panel figure.
#[derive(Debug, Clone)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub y_range: (f64, f64),
    /// A shaded x interval (e.g. the frames of the turn), if any.
    pub highlight: Option<(f64, f64)>,
    pub series: Vec<Series>,
}

pub const BLUE: RGBColor = RGBColor(31, 119, 180);
pub const ORANGE: RGBColor = RGBColor(255, 127, 14);
pub const GREEN: RGBColor = RGBColor(44, 160, 44);
pub const RED: RGBColor = RGBColor(214, 39, 40);
pub const GREY: RGBColor = RGBColor(127, 127, 127);

fn plot_error(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Image {
        path: path.into(),
        msg: format!("drawing the figure: {e}"),
    }
}

/// Encodes an RGB buffer as PNG at `path` (temp file + rename).
pub fn write_png(path: &Path, width: u32, height: u32, rgb: Vec<u8>) -> Result<()> {
    let img = image::RgbImage::from_raw(width, height, rgb).ok_or_else(|| Error::Image {
        path: path.into(),
        msg: "buffer size does not match the image".into(),
    })?;
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| Error::Image {
            path: path.into(),
            msg: e.to_string(),
        })?;
    crate::data::io::write_bytes_atomic(path, &png)
}

/// Draws `panels` in a grid of `cols` columns.
pub fn line_panels(path: &Path, panels: &[Panel], cols: usize) -> Result<()> {
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols).max(1);
    let (w, h) = (480 * cols as u32, 320 * rows as u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
        let areas = root.split_evenly((rows, cols));
        for (panel, area) in panels.iter().zip(areas.iter()) {
            let (x0, x1) = panel
                .series
                .iter()
                .flat_map(|s| s.points.iter().map(|p| p.0))
                .fold((f64::MAX, f64::MIN), |(lo, hi), x| (lo.min(x), hi.max(x)));
            let (x0, x1) = if x0 < x1 { (x0, x1) } else { (0.0, 1.0) };
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, ("sans-serif", 18))
                .margin(10)
                .x_label_area_size(32)
                .y_label_area_size(48)
                .build_cartesian_2d(x0..x1, panel.y_range.0..panel.y_range.1)
                .map_err(|e| plot_error(path, e))?;
            chart
                .configure_mesh()
                .x_desc(&panel.x_label)
                .y_desc(&panel.y_label)
                .light_line_style(RGBColor(235, 235, 235))
                .draw()
                .map_err(|e| plot_error(path, e))?;
            if let Some((a, b)) = panel.highlight {
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(a, panel.y_range.0), (b, panel.y_range.1)],
                        RGBColor(255, 240, 200).filled(),
                    )))
                    .map_err(|e| plot_error(path, e))?;
            }
            for s in &panel.series {
                let colour = s.colour;
                chart
                    .draw_series(LineSeries::new(
                        s.points.iter().cloned(),
                        colour.stroke_width(2),
                    ))
                    .map_err(|e| plot_error(path, e))?
                    .label(&s.name)
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
                    });
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(|e| plot_error(path, e))?;
        }
        root.present().map_err(|e| plot_error(path, e))?;
    }
    write_png(path, w, h, buf)
}

/// One closed-loop drive to draw from above.
#[derive(Debug, Clone)]
pub struct DriveView<'a> {
    pub title: String,
    pub track: &'a Track,
    /// Arc-length window of road to draw.
    pub s_range: (f64, f64),
    /// Centres of the junctions the drive passes, and their half-size.
    pub junctions: Vec<[f64; 2]>,
    pub junction_half: f64,
    /// The town's streets (drawn faintly, so that the exits a route did not
    /// take show); empty on the staircase.
    pub streets: Vec<Segment>,
    pub trajectory: &'a [[f64; 2]],
    pub success: bool,
}

/// Top-down view of several drives, one chart each: the town's other
/// streets (light grey curbs), the route's curbs (black) and lane centre
/// (grey), junction squares (blue), the car's path (green if the drive
/// succeeded, red if not).
pub fn trajectories(path: &Path, title: &str, drives: &[DriveView<'_>], cols: usize) -> Result<()> {
    let cols = cols.max(1);
    let rows = drives.len().div_ceil(cols).max(1);
    let (w, h) = (300 * cols as u32, 300 * rows as u32 + 40);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
        let root = root
            .titled(title, ("sans-serif", 22))
            .map_err(|e| plot_error(path, e))?;
        for (view, area) in drives.iter().zip(root.split_evenly((rows, cols)).iter()) {
            let half = view.track.config.half_road();
            let lane = view.track.config.right_lane_offset();
            let steps = ((view.s_range.1 - view.s_range.0) / 0.5).ceil().max(2.0) as usize;
            let line = |d: f64| -> Vec<(f64, f64)> {
                (0..=steps)
                    .map(|i| {
                        let s = view.s_range.0
                            + (view.s_range.1 - view.s_range.0) * i as f64 / steps as f64;
                        let (p, _) = view.track.point_at(s, d);
                        // Plot y upwards as CARLA's -y (x forward, y right => a map seen from above).
                        (p[0], -p[1])
                    })
                    .collect()
            };
            let (left, right, centre) = (line(-half), line(half), line(lane));
            let path_pts: Vec<(f64, f64)> = view.trajectory.iter().map(|p| (p[0], -p[1])).collect();
            let all = left.iter().chain(&right).chain(&path_pts);
            let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
            for &(x, y) in all {
                (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
            }
            // Equal scales on both axes.
            let span = (x1 - x0).max(y1 - y0) / 2.0 + 3.0;
            let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
            let mut chart = ChartBuilder::on(area)
                .caption(&view.title, ("sans-serif", 15))
                .margin(8)
                .build_cartesian_2d(cx - span..cx + span, cy - span..cy + span)
                .map_err(|e| plot_error(path, e))?;
            let in_view = |(x, y): (f64, f64)| (x - cx).abs() <= span && (y - cy).abs() <= span;
            for seg in &view.streets {
                for d in [-half, half] {
                    let n = (seg.length / 0.5).ceil().max(1.0) as usize;
                    let pts: Vec<(f64, f64)> = (0..=n)
                        .map(|i| {
                            let (p, yaw) = seg.pose_at(seg.length * i as f64 / n as f64);
                            let (sy, cy) = yaw.sin_cos();
                            // Right of the heading is (-sin, cos) (y right).
                            (p[0] - d * sy, -(p[1] + d * cy))
                        })
                        .filter(|&q| in_view(q))
                        .collect();
                    chart
                        .draw_series(LineSeries::new(
                            pts,
                            RGBColor(190, 190, 190).stroke_width(1),
                        ))
                        .map_err(|e| plot_error(path, e))?;
                }
            }
            for (pts, style) in [
                (left, BLACK.stroke_width(2)),
                (right, BLACK.stroke_width(2)),
                (centre, GREY.stroke_width(1)),
            ] {
                chart
                    .draw_series(LineSeries::new(pts, style))
                    .map_err(|e| plot_error(path, e))?;
            }
            let h = view.junction_half;
            for c in &view.junctions {
                let square = vec![
                    (c[0] - h, -c[1] - h),
                    (c[0] + h, -c[1] - h),
                    (c[0] + h, -c[1] + h),
                    (c[0] - h, -c[1] + h),
                    (c[0] - h, -c[1] - h),
                ];
                chart
                    .draw_series(LineSeries::new(square, BLUE.stroke_width(1)))
                    .map_err(|e| plot_error(path, e))?;
            }
            let colour = if view.success { GREEN } else { RED };
            chart
                .draw_series(LineSeries::new(path_pts, colour.stroke_width(2)))
                .map_err(|e| plot_error(path, e))?;
        }
        root.present().map_err(|e| plot_error(path, e))?;
    }
    write_png(path, w, h, buf)
}

/// Lays out equally sized RGB images (`width` x `height`, row-major bytes)
/// in a grid with 2-pixel white gaps, scaled by `scale`.
pub fn image_grid(
    path: &Path,
    rows: &[Vec<Vec<u8>>],
    width: u32,
    height: u32,
    scale: u32,
) -> Result<()> {
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0) as u32;
    let gap = 2;
    let (gw, gh) = (
        cols * (width + gap) - gap.min(cols * (width + gap)),
        rows.len() as u32 * (height + gap) - gap,
    );
    let mut sheet = image::RgbImage::from_pixel(gw.max(1), gh.max(1), image::Rgb([255, 255, 255]));
    for (r, row) in rows.iter().enumerate() {
        for (c, img) in row.iter().enumerate() {
            for (i, px) in img.chunks_exact(3).enumerate() {
                let (x, y) = (i as u32 % width, i as u32 / width);
                sheet.put_pixel(
                    c as u32 * (width + gap) + x,
                    r as u32 * (height + gap) + y,
                    image::Rgb([px[0], px[1], px[2]]),
                );
            }
        }
    }
    let big = image::imageops::resize(
        &sheet,
        sheet.width() * scale,
        sheet.height() * scale,
        image::imageops::FilterType::Nearest,
    );
    let (w, h) = big.dimensions();
    write_png(path, w, h, big.into_raw())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panels_and_grids_write_pngs() {
        let dir = tempfile::tempdir().unwrap();
        let panel = Panel {
            title: "ClearNoon, both sensors".into(),
            x_label: "frame".into(),
            y_label: "multiplier".into(),
            y_range: (-1.0, 1.0),
            highlight: Some((10.0, 20.0)),
            series: vec![Series {
                name: "M_D".into(),
                points: (0..40)
                    .map(|i| (i as f64, (i as f64 / 7.0).sin()))
                    .collect(),
                colour: BLUE,
            }],
        };
        let p = dir.path().join("panels.png");
        line_panels(&p, &[panel.clone(), panel], 2).unwrap();
        let img = image::open(&p).unwrap();
        assert_eq!(img.width(), 960);
        let g = dir.path().join("grid.png");
        image_grid(&g, &[vec![vec![0u8; 4 * 4 * 3]; 3]], 4, 4, 2).unwrap();
        assert_eq!(image::open(&g).unwrap().width(), (3 * 6 - 2) * 2);
    }
}
