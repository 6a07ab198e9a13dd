//! Decoding of bad or unusual inputs: each is a clear, typed error naming the source, or (1×1) what
//! the reference does.

#[allow(unused_imports)] // this file compares no tensors (common re-exports rel_l2)
mod common;

use common::fixture;
use echovla::vision::{decode_image, DecodeLimits, ImageProcessor, PixelBounds, VisionError};

fn limits() -> DecodeLimits {
    DecodeLimits::default()
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn chunk(kind: &[u8; 4], data: &[u8]) -> Vec<u8> {
    let mut out = (data.len() as u32).to_be_bytes().to_vec();
    let mut body = kind.to_vec();
    body.extend_from_slice(data);
    out.extend_from_slice(&body);
    out.extend_from_slice(&crc32(&body).to_be_bytes());
    out
}

fn adler32(bytes: &[u8]) -> u32 {
    let (mut a, mut b) = (1u32, 0u32);
    for &x in bytes {
        a = (a + u32::from(x)) % 65521;
        b = (b + a) % 65521;
    }
    (b << 16) | a
}

/// A PNG that claims `width`×`height` (8-bit RGB) but carries one tiny IDAT: what a decompression
/// bomb's header looks like before its pixels are inflated.
fn png_header(width: u32, height: u32) -> Vec<u8> {
    let mut ihdr = width.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    // zlib stream with one stored deflate block of 16 zero bytes.
    let payload = [0u8; 16];
    let mut zlib = vec![0x78, 0x01, 0x01, 16, 0, !16u8, 0xFF];
    zlib.extend_from_slice(&payload);
    zlib.extend_from_slice(&adler32(&payload).to_be_bytes());
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    png.extend(chunk(b"IHDR", &ihdr));
    png.extend(chunk(b"IDAT", &zlib));
    png.extend(chunk(b"IEND", &[]));
    png
}

/// A BMP file header + BITMAPINFOHEADER (24-bit) claiming `width`×`height`, with no pixel data.
fn bmp_header(width: i32, height: i32) -> Vec<u8> {
    let mut bmp = b"BM".to_vec();
    bmp.extend_from_slice(&54u32.to_le_bytes()); // file size (a lie; the pixels are missing)
    bmp.extend_from_slice(&[0; 4]);
    bmp.extend_from_slice(&54u32.to_le_bytes()); // pixel data offset
    bmp.extend_from_slice(&40u32.to_le_bytes());
    bmp.extend_from_slice(&width.to_le_bytes());
    bmp.extend_from_slice(&height.to_le_bytes());
    bmp.extend_from_slice(&1u16.to_le_bytes());
    bmp.extend_from_slice(&24u16.to_le_bytes());
    bmp.extend_from_slice(&[0; 24]);
    bmp
}

fn encode_png(image: &image::RgbImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    image.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

#[test]
fn decompression_bomb_headers_are_refused_before_decoding() {
    for (bytes, name) in [
        (png_header(20_000, 20_000), "bomb.png"),
        (bmp_header(20_000, 20_000), "bomb.bmp"),
    ] {
        let err = decode_image(&bytes, name, &limits()).unwrap_err();
        assert!(
            matches!(
                err,
                VisionError::TooLarge {
                    width: 20_000,
                    height: 20_000,
                    ..
                }
            ),
            "{name}: {err}"
        );
        let msg = err.to_string();
        assert!(msg.contains(name) && msg.contains("20000x20000"), "{msg}");
    }
    // Under the side limit but over the pixel limit.
    let err = decode_image(&png_header(9_000, 9_000), "wide.png", &limits()).unwrap_err();
    assert!(err.to_string().contains("pixels"), "{err}");
}

#[test]
fn zero_size_inputs_are_refused() {
    let err = decode_image(&[], "empty.jpg", &limits()).unwrap_err();
    assert!(matches!(err, VisionError::Empty { .. }), "{err}");
    assert!(err.to_string().contains("empty.jpg"), "{err}");
    for (bytes, name) in [
        (png_header(0, 0), "zero.png"),
        (bmp_header(0, 5), "zero.bmp"),
    ] {
        let err = decode_image(&bytes, name, &limits()).unwrap_err();
        assert!(
            matches!(
                err,
                VisionError::ZeroSize { .. } | VisionError::Corrupt { .. }
            ),
            "{name}: {err}"
        );
        assert!(err.to_string().contains(name), "{err}");
    }
}

#[test]
fn corrupt_files_are_refused() {
    let good = std::fs::read(fixture("cases/vision_img_196x112/image.png")).unwrap();
    assert!(decode_image(&good, "good.png", &limits()).is_ok());
    // Flip bytes inside the first IDAT chunk: its CRC no longer matches.
    let idat = good.windows(4).position(|w| w == b"IDAT").unwrap();
    let mut bad = good.clone();
    for b in &mut bad[idat + 10..idat + 30] {
        *b ^= 0x5A;
    }
    let err = decode_image(&bad, "bad.png", &limits()).unwrap_err();
    assert!(matches!(err, VisionError::Corrupt { .. }), "{err}");
    assert!(
        err.to_string().contains("bad.png") && err.to_string().contains("PNG"),
        "{err}"
    );

    let truncated = &good[..good.len() / 2];
    let err = decode_image(truncated, "half.png", &limits()).unwrap_err();
    assert!(matches!(err, VisionError::Corrupt { .. }), "{err}");

    // A JPEG cut in the middle of its scan (PIL: "image file is truncated").
    let jpeg_full = std::fs::read(fixture("cases/vision_resize_1600x900/image.jpg")).unwrap();
    let err = decode_image(&jpeg_full[..jpeg_full.len() / 2], "half.jpg", &limits()).unwrap_err();
    assert!(
        err.to_string().contains("truncated") && err.to_string().contains("half.jpg"),
        "{err}"
    );

    // A JPEG cut right after its header: no scan data at all.
    let jpeg = std::fs::read(fixture("cases/vision_resize_1600x900/image.jpg")).unwrap();
    let sos = jpeg.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
    let err = decode_image(&jpeg[..sos], "cut.jpg", &limits()).unwrap_err();
    assert!(matches!(err, VisionError::Corrupt { .. }), "{err}");
    assert!(
        err.to_string().contains("cut.jpg") && err.to_string().contains("JPEG"),
        "{err}"
    );
}

#[test]
fn unsupported_formats_are_named() {
    let gif = b"GIF89a\x01\x00\x01\x00\x00\x00\x00;".to_vec();
    let err = decode_image(&gif, "anim.gif", &limits()).unwrap_err();
    assert!(
        matches!(err, VisionError::UnsupportedFormat { .. }),
        "{err}"
    );
    assert!(
        err.to_string().contains("Gif") && err.to_string().contains("anim.gif"),
        "{err}"
    );
    let tiff = b"II*\x00\x08\x00\x00\x00".to_vec();
    let err = decode_image(&tiff, "scan.tif", &limits()).unwrap_err();
    assert!(err.to_string().contains("Tiff"), "{err}");
    let err = decode_image(b"hello, not an image", "notes.txt", &limits()).unwrap_err();
    assert!(err.to_string().contains("unrecognised"), "{err}");
}

#[test]
fn one_pixel_image_is_upscaled_like_the_reference() {
    // transformers: smart_resize(1, 1) = (56, 56); PIL's bicubic keeps the constant colour.
    let pixel = image::RgbImage::from_pixel(1, 1, image::Rgb([10, 200, 30]));
    let image = decode_image(&encode_png(&pixel), "dot.png", &limits()).unwrap();
    let processor = ImageProcessor::from_model_dir(&fixture("models/tiny-omni")).unwrap();
    let input = processor
        .preprocess(&image, PixelBounds::default(), "dot.png")
        .unwrap();
    assert_eq!(input.grid_thw, vec![[1, 4, 4]]);
    // Each row is C × T × 14 × 14: per channel one value, the reference's -1.6462783 for red 10.
    let red = input.pixel_values[0];
    assert!((red - -1.646_278_3).abs() < 1e-6, "{red}");
    for row in input.pixel_values.chunks_exact(input.row_len) {
        for (c, plane) in row.chunks_exact(2 * 196).enumerate() {
            assert!(
                plane.iter().all(|&v| v == plane[0]),
                "channel {c} is not constant"
            );
        }
    }
}

#[test]
fn extreme_aspect_ratio_is_refused_like_the_reference() {
    let strip = image::RgbImage::new(201, 1);
    let image = decode_image(&encode_png(&strip), "strip.png", &limits()).unwrap();
    let processor = ImageProcessor::default();
    let err = processor
        .preprocess(&image, PixelBounds::default(), "strip.png")
        .unwrap_err();
    assert!(matches!(err, VisionError::AspectRatio { .. }), "{err}");
    assert!(
        err.to_string().contains("strip.png") && err.to_string().contains("200"),
        "{err}"
    );
    // 200:1 is still accepted (transformers: grid (1, 2, 58)).
    let strip = image::RgbImage::new(200, 1);
    let input = processor
        .preprocess(&strip, PixelBounds::default(), "ok.png")
        .unwrap();
    assert_eq!(input.grid_thw, vec![[1, 2, 58]]);
}

#[test]
fn jpegs_decode_to_pils_pixels_in_every_chroma_layout() {
    // NAME.png is PIL's decode of NAME.jpg (tests/fixtures/cases/jpeg_decode/case.json).
    let case: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture("cases/jpeg_decode/case.json")).unwrap(),
    )
    .unwrap();
    let names = case["files"].as_array().unwrap();
    assert_eq!(names.len(), 6);
    for name in names {
        let name = name.as_str().unwrap();
        let jpeg = std::fs::read(fixture(&format!("cases/jpeg_decode/{name}.jpg"))).unwrap();
        let png = std::fs::read(fixture(&format!("cases/jpeg_decode/{name}.png"))).unwrap();
        let got = decode_image(&jpeg, name, &limits()).unwrap();
        let want = decode_image(&png, name, &limits()).unwrap();
        assert_eq!(got.dimensions(), want.dimensions(), "{name}");
        let differing = got
            .as_raw()
            .iter()
            .zip(want.as_raw())
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(
            differing, 0,
            "{name}: {differing} channel values differ from PIL's"
        );
    }
}
