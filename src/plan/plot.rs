//! Trajectory plots (the paper's Fig. 6): bird's-eye view of the predicted and ground-truth
//! trajectories, forward up and left to the left, the prediction coloured by the speed at each
//! waypoint with a colour bar; and the same trajectories projected onto the camera image
//! ([`super::camera`]).
//!
//! Text is drawn with a TrueType font found at run time ([`ensure_font`]: `$ECHOVLA_FONT`, then common
//! system paths) through plotters' pure-Rust `ab_glyph` backend; with no font the plot is drawn without
//! text rather than failing.

use std::path::Path;
use std::sync::OnceLock;

use image::RgbImage;
use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;

use super::camera::CameraCalibration;
use super::types::Waypoint;

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("nothing to plot: the trajectory has no waypoints")]
    Empty,
    #[error("plot size {0}×{1} is too small (at least 200×200)")]
    Size(u32, u32),
    #[error("drawing failed: {0}")]
    Draw(String),
    #[error("cannot read camera image {path}: {message}")]
    Image { path: String, message: String },
    #[error("cannot write {path}: {message}")]
    Write { path: String, message: String },
}

fn draw_err<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError::Draw(e.to_string())
}

const FONT: &str = "sans-serif";
const FONT_PATHS: [&str; 5] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/freefont/FreeSans.ttf",
];

/// Registers a font once per process; whether text can be drawn.
pub fn ensure_font() -> bool {
    static LOADED: OnceLock<bool> = OnceLock::new();
    *LOADED.get_or_init(|| {
        let candidates = std::env::var("ECHOVLA_FONT")
            .ok()
            .into_iter()
            .chain(FONT_PATHS.iter().map(|s| s.to_string()));
        for path in candidates {
            if let Ok(bytes) = std::fs::read(&path) {
                // plotters keeps fonts for the life of the process; this happens once.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font(FONT, FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

/// What to draw.
#[derive(Debug, Clone)]
pub struct PlotInput<'a> {
    pub predicted: &'a [Waypoint],
    /// Ground-truth waypoints at the same times, if known.
    pub ground_truth: Option<&'a [[f64; 2]]>,
    pub title: String,
}

/// Speed (m/s) on the way into each waypoint: from the previous one, the first from the origin at t = 0.
pub fn waypoint_speeds(points: &[Waypoint]) -> Vec<f64> {
    let mut prev = Waypoint {
        t: 0.0,
        x: 0.0,
        y: 0.0,
    };
    points
        .iter()
        .map(|p| {
            let dt = p.t - prev.t;
            let v = if dt > 0.0 {
                (p.x - prev.x).hypot(p.y - prev.y) / dt
            } else {
                0.0
            };
            prev = *p;
            v
        })
        .collect()
}

/// Plot coordinates: (−y, x), so that left is left and forward is up.
fn bev(x: f64, y: f64) -> (f64, f64) {
    (-y, x)
}

/// Axis ranges holding every point and the origin with equal metres per pixel on both axes.
fn bev_ranges(points: &[(f64, f64)], aspect: f64) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (-2.0f64, 2.0f64, -1.0f64, 4.0f64);
    for &(x, y) in points {
        x0 = x0.min(x - 1.0);
        x1 = x1.max(x + 1.0);
        y0 = y0.min(y - 1.0);
        y1 = y1.max(y + 1.0);
    }
    let (w, h) = (x1 - x0, y1 - y0);
    if w / h < aspect {
        let grow = (h * aspect - w) / 2.0;
        ((x0 - grow, x1 + grow), (y0, y1))
    } else {
        let grow = (w / aspect - h) / 2.0;
        ((x0, x1), (y0 - grow, y1 + grow))
    }
}

/// The bird's-eye-view plot as an RGB image of `width`×`height`.
pub fn render_bev(input: &PlotInput, width: u32, height: u32) -> Result<RgbImage, PlotError> {
    if input.predicted.is_empty() {
        return Err(PlotError::Empty);
    }
    if width < 200 || height < 200 {
        return Err(PlotError::Size(width, height));
    }
    let text = ensure_font();
    let speeds = waypoint_speeds(input.predicted);
    let (vmin, vmax) = speed_bounds(&speeds);
    let pred: Vec<(f64, f64)> = input.predicted.iter().map(|w| bev(w.x, w.y)).collect();
    let gt: Vec<(f64, f64)> = input
        .ground_truth
        .unwrap_or(&[])
        .iter()
        .map(|p| bev(p[0], p[1]))
        .collect();
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        let (main, bar) = root.split_horizontally(width - 100);
        let all: Vec<(f64, f64)> = pred.iter().chain(&gt).copied().collect();
        let aspect = (width as f64 - 160.0) / (height as f64 - 80.0);
        let ((x0, x1), (y0, y1)) = bev_ranges(&all, aspect.max(0.1));
        let mut builder = ChartBuilder::on(&main);
        builder.margin(12);
        if text {
            builder
                .caption(&input.title, (FONT, 18))
                .x_label_area_size(36)
                .y_label_area_size(44);
        }
        let mut chart = builder
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(draw_err)?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc("lateral (m, left positive)")
                .y_desc("forward (m)")
                .label_style((FONT, 13))
                .axis_desc_style((FONT, 14))
                .x_label_formatter(&|v| format!("{:.0}", -v));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(draw_err)?;
        // The ego vehicle now, at the origin.
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(-0.925, -2.042), (0.925, 2.042)],
                RGBColor(120, 120, 120).stroke_width(2),
            )))
            .map_err(draw_err)?;
        if !gt.is_empty() {
            let line: Vec<(f64, f64)> = std::iter::once((0.0, 0.0))
                .chain(gt.iter().copied())
                .collect();
            let gt_series = chart
                .draw_series(LineSeries::new(line, RGBColor(220, 50, 50).stroke_width(2)))
                .map_err(draw_err)?;
            if text {
                gt_series.label("ground truth").legend(|(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], RGBColor(220, 50, 50))
                });
            }
            chart
                .draw_series(gt.iter().map(|&p| Cross::new(p, 5, RGBColor(220, 50, 50))))
                .map_err(draw_err)?;
        }
        let colour = |v: f64| ViridisRGB::get_color_normalized(v, vmin, vmax);
        let mut prev = (0.0, 0.0);
        for (&p, &v) in pred.iter().zip(&speeds) {
            chart
                .draw_series(LineSeries::new(vec![prev, p], colour(v).stroke_width(4)))
                .map_err(draw_err)?;
            prev = p;
        }
        let points = chart
            .draw_series(
                pred.iter()
                    .zip(&speeds)
                    .map(|(&p, &v)| Circle::new(p, 6, colour(v).filled())),
            )
            .map_err(draw_err)?;
        if text {
            let top = colour(vmax);
            points
                .label("prediction (colour: speed)")
                .legend(move |(x, y)| Circle::new((x + 9, y), 5, top.filled()));
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .position(SeriesLabelPosition::UpperLeft)
                .label_font((FONT, 13))
                .draw()
                .map_err(draw_err)?;
        }
        draw_colour_bar(&bar, vmin, vmax, text)?;
        root.present().map_err(draw_err)?;
    }
    RgbImage::from_raw(width, height, buf)
        .ok_or_else(|| PlotError::Draw("the pixel buffer does not match the plot size".into()))
}

fn speed_bounds(speeds: &[f64]) -> (f64, f64) {
    let lo = speeds.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = speeds.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    if hi - lo < 0.1 {
        ((lo - 0.05).max(0.0), (lo - 0.05).max(0.0) + 0.1)
    } else {
        (lo, hi)
    }
}

fn draw_colour_bar<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    vmin: f64,
    vmax: f64,
    text: bool,
) -> Result<(), PlotError> {
    let mut builder = ChartBuilder::on(area);
    builder.margin_top(40).margin_bottom(50).margin_right(12);
    if text {
        builder.y_label_area_size(48);
    } else {
        builder.margin_left(40);
    }
    let mut chart = builder
        .build_cartesian_2d(0.0..1.0, vmin..vmax)
        .map_err(draw_err)?;
    let steps = 100;
    chart
        .draw_series((0..steps).map(|i| {
            let a = vmin + (vmax - vmin) * i as f64 / steps as f64;
            let b = vmin + (vmax - vmin) * (i + 1) as f64 / steps as f64;
            Rectangle::new(
                [(0.0, a), (1.0, b)],
                ViridisRGB::get_color_normalized(a, vmin, vmax).filled(),
            )
        }))
        .map_err(draw_err)?;
    let mut mesh = chart.configure_mesh();
    mesh.disable_x_mesh().disable_y_mesh().disable_x_axis();
    if text {
        mesh.y_desc("speed (m/s)")
            .y_labels(6)
            .y_label_formatter(&|v| format!("{v:.1}"))
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14));
    } else {
        mesh.y_labels(0);
    }
    mesh.draw().map_err(draw_err)
}

/// The trajectories projected onto the camera image (ground plane z = 0 of the ego frame), the
/// prediction coloured by speed, the ground truth in red.
pub fn render_on_camera(
    image: &RgbImage,
    input: &PlotInput,
    calib: &CameraCalibration,
) -> Result<RgbImage, PlotError> {
    if input.predicted.is_empty() {
        return Err(PlotError::Empty);
    }
    let (width, height) = image.dimensions();
    let mut buf = image.as_raw().clone();
    let speeds = waypoint_speeds(input.predicted);
    let (vmin, vmax) = speed_bounds(&speeds);
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        let size = (width as f64, height as f64);
        let project = |x: f64, y: f64| calib.project([x, y, 0.0]);
        let segment = |a: Option<(f64, f64)>, b: Option<(f64, f64)>, style: ShapeStyle| match (a, b)
        {
            (Some(a), Some(b)) => match clip_segment(a, b, size) {
                Some((a, b)) => root
                    .draw(&PathElement::new(vec![a, b], style))
                    .map_err(draw_err),
                None => Ok(()),
            },
            _ => Ok(()),
        };
        let red = RGBColor(220, 50, 50);
        if let Some(gt) = input.ground_truth {
            let pixels: Vec<Option<(f64, f64)>> = gt.iter().map(|p| project(p[0], p[1])).collect();
            for w in pixels.windows(2) {
                segment(w[0], w[1], red.stroke_width(3))?;
            }
            for p in pixels.iter().flatten().filter_map(|&p| inside(p, size)) {
                root.draw(&Cross::new(p, 6, red.stroke_width(2)))
                    .map_err(draw_err)?;
            }
        }
        let mut prev = project(0.0, 0.0);
        for (w, &v) in input.predicted.iter().zip(&speeds) {
            let colour = ViridisRGB::get_color_normalized(v, vmin, vmax);
            let p = project(w.x, w.y);
            segment(prev, p, colour.stroke_width(5))?;
            if let Some(b) = p.and_then(|p| inside(p, size)) {
                root.draw(&Circle::new(b, 7, colour.filled()))
                    .map_err(draw_err)?;
            }
            prev = p;
        }
        root.present().map_err(draw_err)?;
    }
    RgbImage::from_raw(width, height, buf)
        .ok_or_else(|| PlotError::Draw("the pixel buffer does not match the image size".into()))
}

/// The pixel of `p` when it lies in the image.
fn inside(p: (f64, f64), (w, h): (f64, f64)) -> Option<(i32, i32)> {
    (p.0 >= 0.0 && p.0 < w && p.1 >= 0.0 && p.1 < h).then_some((p.0 as i32, p.1 as i32))
}

/// The part of segment a–b inside the image (Liang–Barsky), in pixels.
fn clip_segment(
    a: (f64, f64),
    b: (f64, f64),
    (w, h): (f64, f64),
) -> Option<((i32, i32), (i32, i32))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, a.0),
        (dx, w - 1.0 - a.0),
        (-dy, a.1),
        (dy, h - 1.0 - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    let at = |t: f64| ((a.0 + t * dx).round() as i32, (a.1 + t * dy).round() as i32);
    (t0 <= t1).then(|| (at(t0), at(t1)))
}

pub fn read_image(path: &Path) -> Result<RgbImage, PlotError> {
    image::open(path)
        .map(|i| i.to_rgb8())
        .map_err(|e| PlotError::Image {
            path: path.display().to_string(),
            message: e.to_string(),
        })
}

pub fn save_png(image: &RgbImage, path: &Path) -> Result<(), PlotError> {
    image
        .save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| PlotError::Write {
            path: path.display().to_string(),
            message: e.to_string(),
        })
}

/// For `plan --plot F.png`: the BEV plot of one plan's waypoints.
pub fn plot_plan(waypoints: &[Waypoint], title: &str, path: &Path) -> Result<(), PlotError> {
    let input = PlotInput {
        predicted: waypoints,
        ground_truth: None,
        title: title.to_string(),
    };
    save_png(&render_bev(&input, 800, 800)?, path)
}
