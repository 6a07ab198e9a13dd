//! `echovla image-features` end to end: the dump carries the contract's names and the reference values.

mod common;

use std::process::Command;

use common::{fixture, reference, rel_l2};

fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_echovla"))
        .arg("image-features")
        .args(args)
        .output()
        .expect("the echovla binary runs")
}

#[test]
fn image_dump_matches_the_reference() {
    let dir = tempfile::tempdir().unwrap();
    let dump = dir.path().join("dump.safetensors");
    let model = fixture("models/tiny-omni");
    let image = fixture("cases/vision_img_168x140/image.png");
    let out = run(&[
        "--image",
        image.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--dump",
        dump.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("image_grid_thw [1, 10, 12], 30 tokens"),
        "{stdout}"
    );
    let got = candle_core::safetensors::load(&dump, &candle_core::Device::Cpu).unwrap();
    let r = reference("cases/vision_img_168x140/reference.safetensors");
    assert_eq!(
        got["image_grid_thw"].to_vec2::<i64>().unwrap(),
        r["image_grid_thw"].to_vec2::<i64>().unwrap()
    );
    assert!(rel_l2(&got["pixel_values"], &r["pixel_values"]).unwrap() < 1e-6);
    assert!(rel_l2(&got["image_embeds"], &r["image_embeds"]).unwrap() < 1e-4);
}

#[test]
fn frames_dump_uses_the_video_names() {
    let dir = tempfile::tempdir().unwrap();
    let dump = dir.path().join("dump.safetensors");
    let frames: Vec<String> = (0..3)
        .map(|i| {
            fixture(&format!("cases/vision_video_3f/frame_{i}.png"))
                .display()
                .to_string()
        })
        .collect();
    let mut args = vec!["--frames"];
    args.extend(frames.iter().map(String::as_str));
    args.extend([
        "--fps",
        "4",
        "--min-pixels",
        "3136",
        "--dump",
        dump.to_str().unwrap(),
    ]);
    let out = run(&args);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("video_grid_thw [2, 6, 8], 24 tokens, second_per_grid 0.5"),
        "{stdout}"
    );
    let got = candle_core::safetensors::load(&dump, &candle_core::Device::Cpu).unwrap();
    let r = reference("cases/vision_video_3f/reference.safetensors");
    assert!(rel_l2(&got["pixel_values_videos"], &r["pixel_values_videos"]).unwrap() < 1e-6);
    assert!(
        !got.contains_key("video_embeds"),
        "no --model, no embeddings"
    );
}

#[test]
fn bad_image_fails_with_its_name() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("broken.png");
    std::fs::write(&path, b"\x89PNG\r\n\x1a\nnot really").unwrap();
    let out = run(&["--image", path.to_str().unwrap()]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("broken.png"), "{stderr}");
}
