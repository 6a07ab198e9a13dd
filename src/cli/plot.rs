//! `echovla plot --pred F.json [--gt F.json] --out F.png [--image CAM.jpg --calibration C.json
//! --camera-out F.png]`: the paper's Fig. 6 bird's-eye view, and optionally the projection onto the
//! camera image.
//!
//! A trajectory file may be a plan (`{"waypoints": [{"t", "x", "y"}, ...]}`), a plan response
//! (`{"plan": {...}}`), an evaluation line (`{"trajectory": [[x, y], ...]}`, waypoints 0.5 s apart
//! from t = 0.5 s) or a modulation file (`{"waypoints": [[x, y], ...], "duration": T}`, first point at
//! t = 0).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use serde_json::Value;

use crate::plan::camera::CameraCalibration;
use crate::plan::eval::WAYPOINT_SPACING_S;
use crate::plan::plot::{read_image, render_bev, render_on_camera, save_png, PlotInput};
use crate::plan::Waypoint;

#[derive(Debug, clap::Args)]
pub struct PlotArgs {
    #[arg(long)]
    pub pred: PathBuf,
    #[arg(long)]
    pub gt: Option<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value = "EchoVLA plan")]
    pub title: String,
    #[arg(long, default_value_t = 800)]
    pub width: u32,
    #[arg(long, default_value_t = 800)]
    pub height: u32,
    /// Camera image to draw the trajectories on (needs --calibration).
    #[arg(long, requires = "calibration")]
    pub image: Option<PathBuf>,
    /// nuScenes-style calibration JSON: camera_intrinsic, translation, rotation (w, x, y, z).
    #[arg(long, requires = "image")]
    pub calibration: Option<PathBuf>,
    /// Where the camera overlay goes (default: OUT with `_camera` before the extension).
    #[arg(long)]
    pub camera_out: Option<PathBuf>,
}

pub fn run(args: PlotArgs) -> anyhow::Result<()> {
    let predicted = read_trajectory(&args.pred)?;
    let ground_truth: Option<Vec<[f64; 2]>> = match &args.gt {
        Some(path) => Some(read_trajectory(path)?.iter().map(|w| [w.x, w.y]).collect()),
        None => None,
    };
    let input = PlotInput {
        predicted: &predicted,
        ground_truth: ground_truth.as_deref(),
        title: args.title.clone(),
    };
    save_png(&render_bev(&input, args.width, args.height)?, &args.out)?;
    eprintln!("wrote {}", args.out.display());
    if let (Some(image), Some(calibration)) = (&args.image, &args.calibration) {
        let calib = CameraCalibration::from_file(calibration)?;
        let overlay = render_on_camera(&read_image(image)?, &input, &calib)?;
        let out = args
            .camera_out
            .clone()
            .unwrap_or_else(|| camera_path(&args.out));
        save_png(&overlay, &out)?;
        eprintln!("wrote {}", out.display());
    }
    Ok(())
}

fn camera_path(out: &Path) -> PathBuf {
    let stem = out
        .file_stem()
        .map_or_else(|| "plot".into(), |s| s.to_string_lossy().into_owned());
    out.with_file_name(format!("{stem}_camera.png"))
}

/// Reads any of the trajectory shapes in the module docs.
pub fn read_trajectory(path: &Path) -> anyhow::Result<Vec<Waypoint>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let value: Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    waypoints_from_json(&value).with_context(|| format!("{}: no trajectory", path.display()))
}

pub fn waypoints_from_json(value: &Value) -> anyhow::Result<Vec<Waypoint>> {
    if let Some(plan) = value.get("plan") {
        return waypoints_from_json(plan);
    }
    let list = value
        .get("waypoints")
        .or_else(|| value.get("trajectory"))
        .and_then(Value::as_array)
        .context("expected a \"waypoints\" or \"trajectory\" list")?;
    if list.first().is_some_and(Value::is_object) {
        return list
            .iter()
            .enumerate()
            .map(|(i, w)| {
                serde_json::from_value::<Waypoint>(w.clone()).with_context(|| {
                    format!("waypoint {}: expected {{\"t\", \"x\", \"y\"}}", i + 1)
                })
            })
            .collect();
    }
    let points: Vec<[f64; 2]> =
        serde_json::from_value(Value::Array(list.clone())).context("expected [[x, y], ...]")?;
    let times: Vec<f64> = match value.get("duration").and_then(Value::as_f64) {
        Some(duration) if points.len() > 1 => (0..points.len())
            .map(|i| duration * i as f64 / (points.len() - 1) as f64)
            .collect(),
        Some(_) => vec![0.0; points.len()],
        None => (1..=points.len())
            .map(|k| WAYPOINT_SPACING_S * k as f64)
            .collect(),
    };
    if points.is_empty() {
        bail!("the trajectory is empty");
    }
    Ok(points
        .iter()
        .zip(times)
        .map(|(p, t)| Waypoint {
            t,
            x: p[0],
            y: p[1],
        })
        .collect())
}
