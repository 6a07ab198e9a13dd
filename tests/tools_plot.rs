//! Plots: a generated BEV image and a camera overlay, checked for size and non-trivial content.

use echovla::plan::camera::CameraCalibration;
use echovla::plan::plot::{render_bev, render_on_camera, save_png, waypoint_speeds, PlotInput};
use echovla::plan::Waypoint;
use image::{Rgb, RgbImage};

fn plan() -> Vec<Waypoint> {
    [
        (2.1, 0.0),
        (4.5, 0.3),
        (7.0, 1.0),
        (9.3, 2.2),
        (11.4, 3.9),
        (13.0, 6.0),
    ]
    .iter()
    .enumerate()
    .map(|(i, &(x, y))| Waypoint {
        t: 0.5 * (i + 1) as f64,
        x,
        y,
    })
    .collect()
}

const GT: [[f64; 2]; 6] = [
    [2.0, 0.0],
    [4.2, 0.1],
    [6.5, 0.6],
    [8.8, 1.6],
    [10.9, 3.1],
    [12.6, 5.0],
];

#[test]
fn speeds_per_waypoint() {
    let v = waypoint_speeds(&plan());
    assert!((v[0] - 2.1 / 0.5).abs() < 1e-12);
    assert!((v[1] - (2.4f64).hypot(0.3) / 0.5).abs() < 1e-12);
}

#[test]
fn bev_plot_has_content() {
    let predicted = plan();
    let input = PlotInput {
        predicted: &predicted,
        ground_truth: Some(&GT),
        title: "test plan".into(),
    };
    let img = render_bev(&input, 640, 480).expect("a plot");
    assert_eq!(img.dimensions(), (640, 480));
    let white = img.pixels().filter(|p| **p == Rgb([255, 255, 255])).count();
    let total = (640 * 480) as usize;
    // Mostly background, but clearly something drawn.
    assert!(
        white > total / 2 && white < total * 97 / 100,
        "{white} of {total} white"
    );
    // The ground-truth red and viridis colours of the prediction and the colour bar are present.
    let red = img.pixels().filter(|p| **p == Rgb([220, 50, 50])).count();
    assert!(red > 50, "{red} red pixels");
    let colours: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    assert!(colours.len() > 60, "{} distinct colours", colours.len());
    // The colour bar (right 100 px) spans from dark purple to yellow.
    let bar_column: Vec<[u8; 3]> = (0..480).map(|y| img.get_pixel(590, y).0).collect();
    assert!(
        bar_column
            .iter()
            .any(|c| c[2] > c[1] && c[0] > 40 && c[1] < 40),
        "no purple"
    );
    assert!(
        bar_column
            .iter()
            .any(|c| c[0] > 200 && c[1] > 200 && c[2] < 80),
        "no yellow"
    );
    let dir = tempfile::tempdir().expect("a temp dir");
    let path = dir.path().join("plot.png");
    save_png(&img, &path).expect("a PNG");
    let back = image::open(&path).expect("the PNG reads back").to_rgb8();
    assert_eq!(back, img);
}

#[test]
fn empty_and_tiny_plots_are_errors() {
    let input = PlotInput {
        predicted: &[],
        ground_truth: None,
        title: String::new(),
    };
    assert!(render_bev(&input, 640, 480).is_err());
    let predicted = plan();
    let input = PlotInput {
        predicted: &predicted,
        ground_truth: None,
        title: String::new(),
    };
    assert!(render_bev(&input, 100, 480).is_err());
}

#[test]
fn camera_overlay_draws_at_the_projected_points() {
    let calib = CameraCalibration {
        camera_intrinsic: [[1000.0, 0.0, 800.0], [0.0, 1000.0, 450.0], [0.0, 0.0, 1.0]],
        translation: [1.5, 0.0, 1.5],
        rotation: [0.5, -0.5, 0.5, -0.5],
    };
    let camera = RgbImage::from_pixel(1600, 900, Rgb([90, 90, 90]));
    let predicted = plan();
    let input = PlotInput {
        predicted: &predicted,
        ground_truth: Some(&GT),
        title: String::new(),
    };
    let out = render_on_camera(&camera, &input, &calib).expect("an overlay");
    assert_eq!(out.dimensions(), (1600, 900));
    let changed = out
        .pixels()
        .zip(camera.pixels())
        .filter(|(a, b)| a != b)
        .count();
    assert!(
        changed > 500 && changed < 1600 * 900 / 10,
        "{changed} pixels changed"
    );
    let mut inside = 0;
    for w in &predicted {
        let (u, v) = calib.project([w.x, w.y, 0.0]).expect("waypoints are ahead");
        if !(0.0..1600.0).contains(&u) || !(0.0..900.0).contains(&v) {
            continue; // the nearest waypoints fall below the image
        }
        inside += 1;
        let p = out.get_pixel(u as u32, v as u32);
        assert_ne!(*p, Rgb([90, 90, 90]), "nothing drawn at waypoint {w:?}");
    }
    assert!(inside >= 3, "{inside} waypoints in view");
    if let Ok(dir) = std::env::var("ECHOVLA_PLOT_DIR") {
        let input = PlotInput {
            ground_truth: Some(&GT),
            predicted: &predicted,
            title: "test plan".into(),
        };
        save_png(&out, &std::path::Path::new(&dir).join("camera.png")).expect("a PNG");
        save_png(
            &render_bev(&input, 640, 480).expect("a plot"),
            &std::path::Path::new(&dir).join("bev.png"),
        )
        .expect("a PNG");
    }
}
