//! Preprocessing parity with transformers' PIL image processor and the video processor, from the
//! fixture cases' input files and `case.json` overrides.

mod common;

use std::path::Path;

use candle_core::Device;
use common::{fixture, reference, rel_l2};
use echovla::vision::{load_image, DecodeLimits, ImageProcessor, PixelBounds, VideoProcessor};

fn case_json(name: &str) -> serde_json::Value {
    let path = fixture(&format!("cases/{name}/case.json"));
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The `size` override of `processor_overrides.{images,videos}_kwargs`.
fn overrides(case: &serde_json::Value, kwargs: &str) -> PixelBounds {
    let size = &case["processor_overrides"][kwargs]["size"];
    PixelBounds {
        min_pixels: size["shortest_edge"].as_u64().map(|v| v as usize),
        max_pixels: size["longest_edge"].as_u64().map(|v| v as usize),
    }
}

fn model_dir() -> std::path::PathBuf {
    fixture("models/tiny-omni")
}

fn grid_of(t: &candle_core::Tensor) -> Vec<[usize; 3]> {
    t.to_vec2::<i64>()
        .unwrap()
        .iter()
        .map(|g| [g[0] as usize, g[1] as usize, g[2] as usize])
        .collect()
}

/// Preprocesses a case's image; returns (rel L2 of pixel_values, grids equal).
fn image_case(name: &str) -> (f64, bool) {
    let case = case_json(name);
    let processor = ImageProcessor::from_model_dir(&model_dir()).unwrap();
    let conv_path = fixture(&format!("cases/{name}/conversation.json"));
    let conv: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&conv_path).unwrap()).unwrap();
    let file = conv[0]["content"][0]["image"].as_str().unwrap();
    let image = load_image(
        &fixture(&format!("cases/{name}/{file}")),
        &DecodeLimits::default(),
    )
    .unwrap();
    let got = processor
        .preprocess(&image, overrides(&case, "images_kwargs"), file)
        .unwrap();
    let r = reference(&format!("cases/{name}/reference.safetensors"));
    let err = rel_l2(&got.to_tensor(&Device::Cpu).unwrap(), &r["pixel_values"]).unwrap();
    (err, got.grid_thw == grid_of(&r["image_grid_thw"]))
}

#[test]
fn exact_size_images_match_bit_for_bit() {
    for name in ["vision_img_196x112", "vision_img_168x140"] {
        let (err, grid_ok) = image_case(name);
        println!("{name}: pixel_values rel L2 {err:.3e}");
        assert!(grid_ok, "{name}: image_grid_thw differs");
        assert!(err < 1e-6, "{name}: rel L2 {err:.3e}");
    }
}

#[test]
fn resized_camera_jpeg_matches_the_reference() {
    // JPEG decoding is libjpeg-turbo's (PIL's), the resize and normalisation are PIL's: what remains
    // is f32 rounding of the normalisation.
    let (err, grid_ok) = image_case("vision_resize_1600x900");
    println!("vision_resize_1600x900: pixel_values rel L2 {err:.3e}");
    assert!(grid_ok, "image_grid_thw differs");
    assert!(err < 1e-6, "rel L2 {err:.3e}");
}

#[test]
fn clips_match_the_video_processor() {
    let processor = VideoProcessor::from_model_dir(&model_dir()).unwrap();
    for name in ["vision_video_4f", "vision_video_3f", "vision_video_resize"] {
        let case = case_json(name);
        let conv_path = fixture(&format!("cases/{name}/conversation.json"));
        let conv: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&conv_path).unwrap()).unwrap();
        let part = &conv[0]["content"][0];
        let frames: Vec<_> = part["video"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| {
                let path = fixture(&format!("cases/{name}/{}", f.as_str().unwrap()));
                load_image(&path, &DecodeLimits::default()).unwrap()
            })
            .collect();
        let fps = part["fps"].as_f64().unwrap();
        let got = processor
            .preprocess(&frames, fps, overrides(&case, "videos_kwargs"), name)
            .unwrap();
        let r = reference(&format!("cases/{name}/reference.safetensors"));
        let err = rel_l2(
            &got.input.to_tensor(&Device::Cpu).unwrap(),
            &r["pixel_values_videos"],
        )
        .unwrap();
        println!("{name}: pixel_values_videos rel L2 {err:.3e}");
        assert_eq!(got.input.grid_thw, grid_of(&r["video_grid_thw"]), "{name}");
        assert!(err < 1e-6, "{name}: rel L2 {err:.3e}");
        assert_eq!(
            got.second_per_grid,
            case["video_second_per_grid"][0].as_f64().unwrap(),
            "{name}"
        );
    }
}

#[test]
fn omni_video_bounds_apply_without_overrides() {
    // SPEC §7: with the Omni processor's video bounds a 168×112 frame becomes 392×280.
    let processor = VideoProcessor::from_model_dir(&model_dir()).unwrap();
    let frame = image::RgbImage::from_pixel(168, 112, image::Rgb([9, 99, 199]));
    let clip = processor
        .preprocess(&[frame.clone(), frame], 2.0, PixelBounds::default(), "clip")
        .unwrap();
    assert_eq!(clip.input.grid_thw, vec![[1, 20, 28]]);
}

#[test]
fn per_request_bounds_trade_detail_for_tokens() {
    let processor = ImageProcessor::from_model_dir(&model_dir()).unwrap();
    let image = load_image(
        Path::new(&fixture("cases/vision_resize_1600x900/image.jpg")),
        &DecodeLimits::default(),
    )
    .unwrap();
    let full = processor
        .preprocess(&image, PixelBounds::default(), "cam")
        .unwrap();
    assert_eq!(full.grid_thw, vec![[1, 64, 114]]);
    let small = PixelBounds {
        min_pixels: None,
        max_pixels: Some(28 * 28 * 64),
    };
    let few = processor.preprocess(&image, small, "cam").unwrap();
    // transformers: smart_resize(900, 1600, 28, 3136, 50176) = (140, 280).
    assert_eq!(few.grid_thw, vec![[1, 10, 20]]);
    assert_eq!(few.token_counts(2), vec![50]);
}
