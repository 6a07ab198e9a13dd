//! JPEG decoding with libjpeg-turbo's decompressor (as built by mozjpeg, whose changes are on the
//! encoder side), the library behind `PIL.Image.open`: the same integer IDCT (`JDCT_ISLOW`), fancy
//! chroma upsampling and YCbCr → RGB tables, so camera frames decode to PIL's exact pixels. Checked
//! bit for bit against Pillow 13.0 (libjpeg-turbo 3.2) on 4:4:4, 4:2:2 and 4:2:0, progressive, grey
//! and odd-sized images (`tests/vision_decode.rs`).
//!
//! The C code is built without its SIMD paths (no assembler needed to build the crate); libjpeg-turbo
//! keeps those bit-exact with the C ones. CMYK and YCCK files (rare from cameras) are left to the
//! image crate ([`super::decode`]).

use std::panic::{catch_unwind, AssertUnwindSafe};

use super::decode::{check_dimensions, DecodeLimits, RgbImage};
use super::VisionError;

/// The decoded frame, or `None` for a CMYK/YCCK file (decoded elsewhere).
pub(super) fn decode_jpeg(
    bytes: &[u8],
    origin: &str,
    limits: &DecodeLimits,
) -> Result<Option<RgbImage>, VisionError> {
    let corrupt = |detail: String| VisionError::Corrupt {
        origin: origin.to_string(),
        format: "JPEG".into(),
        detail,
    };
    // libjpeg reports fatal errors by unwinding out of the C code (mozjpeg's error manager).
    let decoded = catch_unwind(AssertUnwindSafe(|| -> Result<_, VisionError> {
        let header = mozjpeg::Decompress::new_mem(bytes).map_err(|e| corrupt(e.to_string()))?;
        // libjpeg caps each side at JPEG_MAX_DIMENSION (65500): both fit a u32.
        let (width, height) = header.size();
        let (width, height) = (width as u32, height as u32);
        check_dimensions(width, height, limits, origin)?;
        if matches!(
            header.color_space(),
            mozjpeg::ColorSpace::JCS_CMYK | mozjpeg::ColorSpace::JCS_YCCK
        ) {
            return Ok(None);
        }
        let mut started = header.rgb().map_err(|e| corrupt(e.to_string()))?;
        let pixels: Vec<u8> = started
            .read_scanlines()
            .map_err(|e| corrupt(e.to_string()))?;
        started.finish().map_err(|e| corrupt(e.to_string()))?;
        RgbImage::from_raw(width, height, pixels)
            .map(Some)
            .ok_or_else(|| corrupt("fewer scanlines than the header declares".into()))
    }));
    match decoded {
        Ok(result) => result,
        Err(payload) => {
            let detail = payload
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "libjpeg failed".into());
            Err(corrupt(detail))
        }
    }
}
