//! Image bytes as a request part: the header checked against the server's limits, decoded, then
//! resized and patchified as one image and as a two-frame video. Any input must end in patches or
//! a `VisionError`, never a panic or an allocation past the limits.
#![no_main]

use echovla::server::Limits;
use echovla::vision::{decode_image, ImageProcessor, PixelBounds, VideoProcessor};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // The server's rules with a smaller pixel cap so that one input stays under a second; the
    // checks are the same code. The first byte picks the resize bounds.
    let mut limits = Limits::default();
    limits.max_image_pixels = 1024 * 1024;
    let decode = limits.request_limits().image;
    let Some((&pick, bytes)) = data.split_first() else {
        return;
    };
    let Ok(image) = decode_image(bytes, "image", &decode) else {
        return;
    };
    assert!(u64::from(image.width()) * u64::from(image.height()) <= decode.max_pixels);
    let bounds = PixelBounds {
        min_pixels: Some(56 * 56 * (1 + usize::from(pick & 0x7))),
        max_pixels: Some(28 * 28 * (4 + 64 * usize::from(pick >> 3))),
    };
    if let Ok(input) = ImageProcessor::default().preprocess(&image, bounds, "image") {
        assert_eq!(input.pixel_values.len(), input.rows() * input.row_len);
    }
    let _ = VideoProcessor::default().preprocess(&[image.clone(), image], 2.0, bounds, "frames");
});
