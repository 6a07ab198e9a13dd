//! Vision: camera image decoding and Qwen2-VL-style preprocessing of images and frame sequences.
//!
//! `decode` turns file bytes into RGB the way PIL + transformers' `convert_to_rgb` do, `resample` is a
//! port of PIL's `ImagingResample` (the bicubic resize), `settings` reads the processor config,
//! `preprocess` is the image processor (smart resize, rescale, normalise, patch flattening) and `video`
//! groups frames in time.

pub mod decode;
mod jpeg;
pub mod preprocess;
pub mod resample;
pub mod settings;
pub mod video;

pub use decode::{decode_image, load_image, DecodeLimits, RgbImage};
pub use preprocess::{smart_resize, ImageProcessor, VisionInput};
pub use settings::PixelBounds;
pub use video::{VideoInput, VideoProcessor};

/// Errors of the vision layer; each names the image (file name, request field) it is about.
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    #[error("cannot read image file {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{origin}: the image data is empty")]
    Empty { origin: String },
    #[error("{origin}: unsupported image format: {detail} (accepted: JPEG, PNG, WebP, BMP)")]
    UnsupportedFormat { origin: String, detail: String },
    #[error("{origin}: corrupt or truncated {format} image: {detail}")]
    Corrupt {
        origin: String,
        format: String,
        detail: String,
    },
    #[error("{origin}: the image has zero size ({width}x{height})")]
    ZeroSize {
        origin: String,
        width: u32,
        height: u32,
    },
    #[error("{origin}: image of {width}x{height} exceeds the decode limits ({limit})")]
    TooLarge {
        origin: String,
        width: u32,
        height: u32,
        limit: String,
    },
    #[error(
        "{origin}: aspect ratio {ratio:.1} of a {width}x{height} image exceeds 200 (smart_resize)"
    )]
    AspectRatio {
        origin: String,
        width: usize,
        height: usize,
        ratio: f64,
    },
    #[error("{origin}: invalid processor setting {field}: {message}")]
    Config {
        origin: String,
        field: String,
        message: String,
    },
    #[error("{origin}: {message}")]
    Frames { origin: String, message: String },
    #[error("{origin}: cannot build the tensor: {source}")]
    Tensor {
        origin: String,
        #[source]
        source: candle_core::Error,
    },
}
