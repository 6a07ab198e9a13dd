//! The tools' subcommands end to end on files: modulate JSON in/out, eval from files (malformed lines
//! reported with their numbers), augment writing a WAV, plot writing PNGs.

use echovla::audio::wav::{read_wav_file, AudioLimits};
use echovla::cli::augment::AugmentArgs;
use echovla::cli::eval::report_from_files;
use echovla::cli::modulate::{ModulateArgs, TrajectoryFile};
use echovla::cli::plot::PlotArgs;
use echovla::plan::eval::{CollisionProtocol, Convention};
use echovla::plan::kinematics::KinematicLimits;
use echovla::plan::modulate::modulate;
use echovla::plan::Emotion;

fn fixture(rel: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

#[test]
fn modulate_reads_and_writes_the_documented_json() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let input = dir.path().join("in.json");
    let output = dir.path().join("out.json");
    let points = [
        [0.0, 0.0],
        [2.0, 0.1],
        [4.1, 0.4],
        [6.0, 1.0],
        [7.8, 2.0],
        [9.5, 3.2],
        [11.0, 4.8],
    ];
    std::fs::write(
        &input,
        serde_json::json!({"waypoints": points, "duration": 3.0}).to_string(),
    )
    .expect("an input file");
    let run = |no_noise: bool, seed: u64| {
        echovla::cli::modulate::run(ModulateArgs {
            input: input.display().to_string(),
            emotion: Emotion::Hesitant,
            seed,
            no_noise,
            out: Some(output.clone()),
        })
        .expect("modulate runs");
        let text = std::fs::read_to_string(&output).expect("an output file");
        serde_json::from_str::<TrajectoryFile>(&text).expect("the documented shape")
    };
    let clean = run(true, 0);
    let expected = modulate(&points, 3.0, Emotion::Hesitant, None).expect("valid");
    // JSON carries the shortest round-trip decimal; serde_json's default parser may be 1 ulp off.
    for (a, b) in clean.waypoints.iter().zip(&expected.points) {
        assert!(
            (a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12,
            "{a:?} {b:?}"
        );
    }
    assert_eq!(clean.duration, 3.0);
    assert_eq!(run(false, 5), run(false, 5));
    assert_ne!(run(false, 5).waypoints, clean.waypoints);

    std::fs::write(&input, r#"{"waypoints": [[0, 0]], "duration": -1}"#).expect("an input file");
    let err = echovla::cli::modulate::run(ModulateArgs {
        input: input.display().to_string(),
        emotion: Emotion::Urgent,
        seed: 0,
        no_noise: true,
        out: None,
    })
    .expect_err("a negative duration is refused");
    assert!(
        format!("{err:#}").contains("duration must be a positive"),
        "{err:#}"
    );
    std::fs::write(&input, r#"{"points": []}"#).expect("an input file");
    let err = echovla::cli::modulate::run(ModulateArgs {
        input: input.display().to_string(),
        emotion: Emotion::Urgent,
        seed: 0,
        no_noise: true,
        out: None,
    })
    .expect_err("a wrong shape is refused");
    assert!(format!("{err:#}").contains("in.json"), "{err:#}");
}

#[test]
fn eval_from_files_reports_malformed_lines() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let (pred, gt) = (dir.path().join("pred.jsonl"), dir.path().join("gt.jsonl"));
    let line = |token: &str, dy: f64| {
        format!(
            r#"{{"token": "{token}", "trajectory": [[1,{dy}],[2,{dy}],[3,{dy}],[4,{dy}],[5,{dy}],[6,{dy}]]}}"#
        )
    };
    std::fs::write(&gt, format!("{}\n{}\n", line("a", 0.0), line("b", 0.0))).expect("gt");
    std::fs::write(
        &pred,
        format!(
            "{}\n{{\"token\": \"b\", \"trajectory\": 7}}\n[1, 2\n",
            line("a", 0.3)
        ),
    )
    .expect("pred");
    let report = report_from_files(
        &pred,
        &gt,
        Convention::Stp3,
        CollisionProtocol::Box,
        &KinematicLimits::default(),
    )
    .expect("the files are read");
    assert_eq!(report.samples, 1);
    assert!((report.l2.avg.expect("scored") - 0.3).abs() < 1e-12);
    let lines: Vec<(String, Option<usize>)> = report
        .problems
        .iter()
        .map(|p| (p.file.clone(), p.line))
        .collect();
    let pred_name = pred.display().to_string();
    let gt_name = gt.display().to_string();
    assert!(lines.contains(&(pred_name.clone(), Some(2))), "{lines:?}");
    assert!(lines.contains(&(pred_name, Some(3))), "{lines:?}");
    assert!(
        lines.contains(&(gt_name, Some(2))),
        "b has no readable prediction: {lines:?}"
    );
    assert!(report_from_files(
        &dir.path().join("absent.jsonl"),
        &gt,
        Convention::Uniad,
        CollisionProtocol::Box,
        &KinematicLimits::default(),
    )
    .is_err());
}

#[test]
fn augment_writes_a_variant() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let out = dir.path().join("urgent.wav");
    let audio = fixture("tools/pull_over.wav");
    echovla::cli::augment::run(AugmentArgs {
        audio: audio.clone(),
        emotion: Emotion::Urgent,
        out: out.clone(),
        seed: Some(3),
        jitter: 0.1,
        tempo: None,
        semitones: None,
        gain_db: None,
    })
    .expect("augment runs");
    let original = read_wav_file(&audio, &AudioLimits::default()).expect("the fixture");
    let variant = read_wav_file(&out, &AudioLimits::default()).expect("the variant");
    assert_eq!(variant.sample_rate_hz, original.sample_rate_hz);
    let ratio = variant.duration_s() / original.duration_s();
    // 1.25× tempo, jittered by ±10 % of its log: between 1.25^-1.1 and 1.25^-0.9.
    assert!(
        ratio > 1.25f64.powf(-1.1) - 1e-3 && ratio < 1.25f64.powf(-0.9) + 1e-3,
        "{ratio}"
    );
    let err = echovla::cli::augment::run(AugmentArgs {
        audio,
        emotion: Emotion::Normal,
        out,
        seed: None,
        jitter: 0.1,
        tempo: None,
        semitones: None,
        gain_db: None,
    })
    .expect_err("normal has no variant");
    assert!(err.to_string().contains("urgent or hesitant"), "{err}");
}

#[test]
fn plot_writes_pngs() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let pred = dir.path().join("plan.json");
    let gt = dir.path().join("gt.json");
    let calib = dir.path().join("calib.json");
    let camera = dir.path().join("cam.png");
    std::fs::write(
        &pred,
        r#"{"text": "...", "plan": {"waypoints": [{"t": 0.5, "x": 2.0, "y": 0.0}, {"t": 1.0, "x": 4.5, "y": 0.2}, {"t": 1.5, "x": 7.2, "y": 0.8}]}}"#,
    )
    .expect("a plan");
    std::fs::write(
        &gt,
        r#"{"token": "x", "trajectory": [[2, 0], [4, 0], [6, 0.5]]}"#,
    )
    .expect("gt");
    std::fs::write(
        &calib,
        r#"{"camera_intrinsic": [[1000, 0, 400], [0, 1000, 225], [0, 0, 1]], "translation": [1.5, 0, 1.5], "rotation": [0.5, -0.5, 0.5, -0.5]}"#,
    )
    .expect("a calibration");
    image::RgbImage::from_pixel(800, 450, image::Rgb([40, 40, 40]))
        .save(&camera)
        .expect("a camera image");
    let out = dir.path().join("bev.png");
    echovla::cli::plot::run(PlotArgs {
        pred,
        gt: Some(gt),
        out: out.clone(),
        title: "t".into(),
        width: 500,
        height: 400,
        image: Some(camera),
        calibration: Some(calib),
        camera_out: None,
    })
    .expect("plot runs");
    let bev = image::open(&out).expect("the BEV PNG").to_rgb8();
    assert_eq!(bev.dimensions(), (500, 400));
    let overlay = image::open(dir.path().join("bev_camera.png")).expect("the overlay PNG");
    assert_eq!((overlay.width(), overlay.height()), (800, 450));
}
