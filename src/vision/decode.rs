//! Image decoding (JPEG, PNG, WebP, BMP) to 8-bit RGB, matching what the reference pipeline sees after
//! `PIL.Image.open` and transformers' `image_transforms.convert_to_rgb`:
//!
//! * grey is replicated to three channels;
//! * any alpha channel (RGBA, LA, palette or grey with a tRNS key) is composited onto opaque white
//!   with PIL's integer `alpha_composite` rounding — not dropped;
//! * 16-bit RGB(A) keeps the high byte (PIL unpacks `RGB;16B` that way), 16-bit grey is clipped to
//!   255 (PIL's `I;16` → `RGB` conversion clips).
//!
//! PNG, BMP and WebP decode to PIL's exact pixels, and so does JPEG: it goes through libjpeg-turbo's
//! decoder, PIL's own ([`super::jpeg`]). Only CMYK/YCCK JPEGs use zune-jpeg (the image crate's
//! decoder), which is not bit-exact with libjpeg-turbo (its IDCT, 14-bit colour conversion and
//! two-step chroma upsampling put ±1–2 on some pixels).
//!
//! EXIF orientation is not applied (neither `Image.open` nor the processor applies it). The header is
//! checked against [`DecodeLimits`] before any pixel buffer is allocated, so a decompression bomb is
//! refused cheaply.

use std::io::Cursor;
use std::path::Path;

use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader};

use super::VisionError;

pub use image::RgbImage;

/// What a request's image may be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Largest accepted width or height in pixels.
    pub max_side: u32,
    /// Largest accepted width × height.
    pub max_pixels: u64,
    /// Cap on what the decoder may allocate while decoding (image crate `Limits::max_alloc`).
    pub max_alloc_bytes: u64,
}

impl Default for DecodeLimits {
    /// Room for any camera or phone photo (8K video is 33 MP, phones 50 MP) but far below a bomb:
    /// PIL warns from 89 MP and refuses from 179 MP.
    fn default() -> Self {
        Self {
            max_side: 16_384,
            max_pixels: 64_000_000,
            max_alloc_bytes: 512 * 1024 * 1024,
        }
    }
}

/// Reads and decodes an image file; errors name the path.
pub fn load_image(path: &Path, limits: &DecodeLimits) -> Result<RgbImage, VisionError> {
    let bytes = std::fs::read(path).map_err(|source| VisionError::Io {
        path: path.display().to_string(),
        source,
    })?;
    decode_image(&bytes, &path.display().to_string(), limits)
}

/// Decodes image bytes; `origin` names the source (file name, request field) in errors.
pub fn decode_image(
    bytes: &[u8],
    origin: &str,
    limits: &DecodeLimits,
) -> Result<RgbImage, VisionError> {
    let origin = origin.to_string();
    if bytes.is_empty() {
        return Err(VisionError::Empty { origin });
    }
    let format = detect_format(bytes, &origin)?;
    let corrupt = |e: image::ImageError| VisionError::Corrupt {
        origin: origin.clone(),
        format: format_name(format).to_string(),
        detail: e.to_string(),
    };
    if format == ImageFormat::Jpeg && !jpeg_has_end_marker(bytes) {
        // Decoders fill a cut-off scan with grey (libjpeg with a warning); PIL refuses it ("image file is truncated").
        return Err(VisionError::Corrupt {
            origin,
            format: "JPEG".into(),
            detail: "truncated: no end-of-image marker after the scan data".into(),
        });
    }
    if format == ImageFormat::Jpeg {
        if let Some(image) = super::jpeg::decode_jpeg(bytes, &origin, limits)? {
            return Ok(image);
        }
    }
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    let mut image_limits = image::Limits::default();
    image_limits.max_image_width = Some(limits.max_side);
    image_limits.max_image_height = Some(limits.max_side);
    image_limits.max_alloc = Some(limits.max_alloc_bytes);
    // The decoder's own limit check would fire first with a generic message; ours names the sizes.
    reader.no_limits();
    let mut decoder = reader.into_decoder().map_err(corrupt)?;
    let (width, height) = decoder.dimensions();
    check_dimensions(width, height, limits, &origin)?;
    decoder.set_limits(image_limits).map_err(corrupt)?;
    let image = DynamicImage::from_decoder(decoder).map_err(corrupt)?;
    to_rgb(image, &origin)
}

fn detect_format(bytes: &[u8], origin: &str) -> Result<ImageFormat, VisionError> {
    let unsupported = |detail: String| VisionError::UnsupportedFormat {
        origin: origin.to_string(),
        detail,
    };
    match image::guess_format(bytes) {
        Ok(f @ (ImageFormat::Jpeg | ImageFormat::Png | ImageFormat::WebP | ImageFormat::Bmp)) => {
            Ok(f)
        }
        Ok(other) => Err(unsupported(format!("{other:?}"))),
        Err(_) => Err(unsupported("unrecognised file signature".into())),
    }
}

/// Whether an EOI marker (FF D9) follows the last start-of-scan (FF DA). Inside entropy-coded data
/// 0xFF is always followed by 0x00 or a restart marker, so neither pair can occur there; markers of an
/// EXIF thumbnail come before the main image's scans.
fn jpeg_has_end_marker(bytes: &[u8]) -> bool {
    let last = |pair: [u8; 2]| bytes.windows(2).rposition(|w| w == pair);
    match (last([0xFF, 0xDA]), last([0xFF, 0xD9])) {
        (Some(sos), Some(eoi)) => eoi > sos,
        _ => false,
    }
}

fn format_name(format: ImageFormat) -> &'static str {
    match format {
        ImageFormat::Jpeg => "JPEG",
        ImageFormat::Png => "PNG",
        ImageFormat::WebP => "WebP",
        ImageFormat::Bmp => "BMP",
        _ => "image",
    }
}

pub(super) fn check_dimensions(
    width: u32,
    height: u32,
    limits: &DecodeLimits,
    origin: &str,
) -> Result<(), VisionError> {
    if width == 0 || height == 0 {
        return Err(VisionError::ZeroSize {
            origin: origin.to_string(),
            width,
            height,
        });
    }
    let too_large = |limit: String| VisionError::TooLarge {
        origin: origin.to_string(),
        width,
        height,
        limit,
    };
    if width > limits.max_side || height > limits.max_side {
        return Err(too_large(format!(
            "at most {} pixels a side",
            limits.max_side
        )));
    }
    if u64::from(width) * u64::from(height) > limits.max_pixels {
        return Err(too_large(format!("at most {} pixels", limits.max_pixels)));
    }
    Ok(())
}

/// Converts any decoded layout to RGB8 as PIL `convert("RGB")` after `convert_to_rgb` would.
fn to_rgb(image: DynamicImage, origin: &str) -> Result<RgbImage, VisionError> {
    let (width, height) = (image.width(), image.height());
    let rgb: Vec<u8> = match image {
        DynamicImage::ImageRgb8(img) => return Ok(img),
        DynamicImage::ImageLuma8(img) => img.into_raw().iter().flat_map(|&v| [v; 3]).collect(),
        DynamicImage::ImageLumaA8(img) => img
            .into_raw()
            .chunks_exact(2)
            .flat_map(|p| [composite_on_white(p[0], p[1]); 3])
            .collect(),
        DynamicImage::ImageRgba8(img) => img
            .into_raw()
            .chunks_exact(4)
            .flat_map(|p| rgba_on_white([p[0], p[1], p[2], p[3]]))
            .collect(),
        DynamicImage::ImageLuma16(img) => img
            .into_raw()
            .iter()
            .flat_map(|&v| [v.min(255) as u8; 3])
            .collect(),
        DynamicImage::ImageLumaA16(img) => img
            .into_raw()
            .chunks_exact(2)
            .flat_map(|p| [composite_on_white(high_byte(p[0]), high_byte(p[1])); 3])
            .collect(),
        DynamicImage::ImageRgb16(img) => img.into_raw().iter().map(|&v| high_byte(v)).collect(),
        DynamicImage::ImageRgba16(img) => img
            .into_raw()
            .chunks_exact(4)
            .flat_map(|p| rgba_on_white([p[0], p[1], p[2], p[3]].map(high_byte)))
            .collect(),
        other => {
            return Err(VisionError::UnsupportedFormat {
                origin: origin.to_string(),
                detail: format!("pixel layout {:?}", other.color()),
            })
        }
    };
    Ok(RgbImage::from_raw(width, height, rgb)
        .expect("three bytes per pixel were produced for every pixel"))
}

fn high_byte(v: u16) -> u8 {
    (v >> 8) as u8
}

fn rgba_on_white([r, g, b, a]: [u8; 4]) -> [u8; 3] {
    [
        composite_on_white(r, a),
        composite_on_white(g, a),
        composite_on_white(b, a),
    ]
}

/// One channel of PIL's `ImagingAlphaComposite` (scalar path) with an opaque white destination,
/// as transformers' `convert_to_rgb` does: 7 extra bits of precision and a rounded ÷255.
fn composite_on_white(value: u8, alpha: u8) -> u8 {
    const PRECISION_BITS: u32 = 7;
    let (v, a) = (u32::from(value), u32::from(alpha));
    if a == 0 {
        return 255;
    }
    // dst.a = 255, so outa255 = 255·255 and coef1 = a·2^7 exactly.
    let coef1 = a << PRECISION_BITS;
    let coef2 = (255 << PRECISION_BITS) - coef1;
    let tmp = v * coef1 + 255 * coef2 + (0x80 << PRECISION_BITS);
    let div255 = ((tmp >> 8) + tmp) >> 8;
    (div255 >> PRECISION_BITS) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    fn encode(image: DynamicImage, format: ImageFormat) -> Vec<u8> {
        let mut out = Cursor::new(Vec::new());
        image.write_to(&mut out, format).unwrap();
        out.into_inner()
    }

    #[test]
    fn composite_matches_round_half_up_of_the_blend() {
        // Verified exhaustively against PIL 13 `convert_to_rgb` (all 65 536 value/alpha pairs).
        for a in 0..=255u32 {
            for v in 0..=255u32 {
                let exact = (v * a + 255 * (255 - a)) as f64 / 255.0;
                let expected = (exact + 0.5).floor() as u8;
                assert_eq!(
                    composite_on_white(v as u8, a as u8),
                    expected,
                    "v={v} a={a}"
                );
            }
        }
    }

    #[test]
    fn rgba_png_is_composited_on_white() {
        let mut img = image::RgbaImage::new(2, 1);
        img.put_pixel(0, 0, image::Rgba([10, 20, 30, 0]));
        img.put_pixel(1, 0, image::Rgba([100, 0, 200, 128]));
        let bytes = encode(DynamicImage::ImageRgba8(img), ImageFormat::Png);
        let rgb = decode_image(&bytes, "t.png", &DecodeLimits::default()).unwrap();
        assert_eq!(rgb.get_pixel(0, 0).0, [255, 255, 255]);
        // 100·128/255 + 255·127/255 = 177.2 ; 0 + 127 = 127 ; 200·128/255 + 127 = 227.4
        assert_eq!(rgb.get_pixel(1, 0).0, [177, 127, 227]);
    }

    #[test]
    fn grey_is_replicated_and_16_bit_follows_pil() {
        let grey = image::GrayImage::from_raw(2, 1, vec![7, 250]).unwrap();
        let bytes = encode(DynamicImage::ImageLuma8(grey), ImageFormat::Png);
        let rgb = decode_image(&bytes, "g.png", &DecodeLimits::default()).unwrap();
        assert_eq!(rgb.into_raw(), vec![7, 7, 7, 250, 250, 250]);

        let grey16 =
            image::ImageBuffer::<image::Luma<u16>, _>::from_raw(2, 1, vec![179, 18176]).unwrap();
        let bytes = encode(DynamicImage::ImageLuma16(grey16), ImageFormat::Png);
        let rgb = decode_image(&bytes, "g16.png", &DecodeLimits::default()).unwrap();
        assert_eq!(rgb.into_raw(), vec![179, 179, 179, 255, 255, 255]);

        let rgb16 =
            image::ImageBuffer::<image::Rgb<u16>, _>::from_raw(1, 1, vec![31010, 33542, 49490])
                .unwrap();
        let bytes = encode(DynamicImage::ImageRgb16(rgb16), ImageFormat::Png);
        let rgb = decode_image(&bytes, "c16.png", &DecodeLimits::default()).unwrap();
        assert_eq!(rgb.into_raw(), vec![121, 131, 193]);
    }

    #[test]
    fn limits_name_the_sizes() {
        let img = DynamicImage::ImageRgb8(RgbImage::new(40, 30));
        let bytes = encode(img, ImageFormat::Bmp);
        let limits = DecodeLimits {
            max_pixels: 1000,
            ..DecodeLimits::default()
        };
        let err = decode_image(&bytes, "cam.bmp", &limits).unwrap_err();
        assert!(
            matches!(
                err,
                VisionError::TooLarge {
                    width: 40,
                    height: 30,
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("cam.bmp"), "{err}");
    }
}
