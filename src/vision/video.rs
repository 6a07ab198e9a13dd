//! Frame sequences (a camera stream) as the Qwen2-VL video processor groups them
//! (`qwen2_vl/video_processing_qwen2_vl.py::Qwen2VLVideoProcessor`, called by `Qwen2_5OmniProcessor`):
//! every frame smart-resized with the video pixel bounds, an odd count padded by repeating the last
//! frame, rows temporal-step major with two consecutive frames per row.
//!
//! The Omni processor's `videos_kwargs` fix the bounds to 128·28·28 … 768·28·28 pixels, overriding the
//! checkpoint's processor config; only a request may change them. Frames are resized as torchvision
//! resizes u8 tensors (`resample::resize_rgb8_torch`: not PIL's rounding, which differs on up to a
//! quarter of the pixels by up to 4 levels). Rescale and normalisation follow the torchvision
//! backend's fused arithmetic.

use std::path::Path;

use serde_json::Value;

use super::preprocess::patchify;
use super::resample::{resize_rgb8_torch, Filter};
use super::settings::{load_sections, NormalizeOrder, PatchSettings};
use super::{PixelBounds, RgbImage, VisionError, VisionInput};

/// A preprocessed clip: patches, grid and the timing TMRoPE needs.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoInput {
    /// `pixel_values_videos` and `video_grid_thw` (one entry).
    pub input: VisionInput,
    /// `video_second_per_grid` = temporal_patch_size / fps.
    pub second_per_grid: f64,
}

impl VideoInput {
    /// Start time in seconds of each temporal step (k · second_per_grid).
    pub fn temporal_step_times_s(&self) -> Vec<f64> {
        let steps = self.input.grid_thw.first().map_or(0, |g| g[0]);
        (0..steps)
            .map(|k| k as f64 * self.second_per_grid)
            .collect()
    }
}

/// The processor's frame rate when the request gives none (`Qwen2_5OmniProcessor._process_videos`).
pub const DEFAULT_FPS: f64 = 2.0;

/// The frame rate of frames taken at `timestamps_s` (uniform spacing required, as the reference
/// knows only one fps per clip).
pub fn fps_from_timestamps(timestamps_s: &[f64]) -> Result<f64, VisionError> {
    let invalid = |message: String| VisionError::Frames {
        origin: "frame timestamps".into(),
        message,
    };
    if timestamps_s.len() < 2 {
        return Err(invalid(
            "need at least two timestamps to derive a frame rate".into(),
        ));
    }
    let steps: Vec<f64> = timestamps_s.windows(2).map(|w| w[1] - w[0]).collect();
    if steps.iter().any(|d| !d.is_finite() || *d <= 0.0) {
        return Err(invalid(
            "timestamps must be finite and strictly increasing".into(),
        ));
    }
    let mean = steps.iter().sum::<f64>() / steps.len() as f64;
    if steps.iter().any(|d| (d - mean).abs() > 0.1 * mean) {
        return Err(invalid(format!(
            "frames are not evenly spaced (steps {:.4}..{:.4} s); one fps per clip is supported",
            steps.iter().cloned().fold(f64::INFINITY, f64::min),
            steps.iter().cloned().fold(0.0, f64::max)
        )));
    }
    Ok(1.0 / mean)
}

/// The video processor configured from a checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoProcessor {
    settings: PatchSettings,
}

impl Default for VideoProcessor {
    fn default() -> Self {
        Self::from_config(&Value::Object(Default::default()), "defaults")
            .expect("the class defaults are valid settings")
    }
}

impl VideoProcessor {
    /// `Qwen2_5OmniProcessor.videos_kwargs` size: 128·28·28 to 768·28·28 pixels per frame.
    pub const OMNI_BOUNDS: (usize, usize) = (128 * 28 * 28, 768 * 28 * 28);

    /// From the raw `video_processor` section; an empty one falls back to `image_processor`, as the
    /// flat `preprocessor_config.json` of released repos serves both. Pixel bounds in the section are
    /// ignored: the Omni processor overrides them.
    pub fn from_sections(video: &Value, image: &Value, origin: &str) -> Result<Self, VisionError> {
        let empty = video.as_object().is_none_or(|o| o.is_empty());
        Self::from_config(if empty { image } else { video }, origin)
    }

    pub fn from_config(section: &Value, origin: &str) -> Result<Self, VisionError> {
        let mut settings = PatchSettings::from_json(section, Self::OMNI_BOUNDS, origin)?;
        (settings.min_pixels, settings.max_pixels) = Self::OMNI_BOUNDS;
        // torch's u8 resize kernel exists for these two; transformers turns others into other
        // torchvision modes (or errors), which this port does not reproduce.
        if let Some(f) = settings.filter {
            if !matches!(f, Filter::Bicubic | Filter::Bilinear) {
                return Err(VisionError::Config {
                    origin: origin.to_string(),
                    field: "resample".into(),
                    message: format!(
                        "{f:?} is not supported for video frames (bicubic 3 or bilinear 2)"
                    ),
                });
            }
        }
        Ok(Self { settings })
    }

    pub fn from_model_dir(dir: &Path) -> Result<Self, VisionError> {
        let s = load_sections(dir)?;
        Self::from_sections(
            &s.video_processor,
            &s.image_processor,
            &dir.display().to_string(),
        )
    }

    pub fn merge_size(&self) -> usize {
        self.settings.merge_size
    }

    pub fn temporal_patch_size(&self) -> usize {
        self.settings.temporal_patch_size
    }

    /// Frames (all one size) at `fps` → patch rows, `video_grid_thw` and `second_per_grid`.
    pub fn preprocess(
        &self,
        frames: &[RgbImage],
        fps: f64,
        overrides: PixelBounds,
        origin: &str,
    ) -> Result<VideoInput, VisionError> {
        let s = &self.settings;
        let invalid = |message: String| VisionError::Frames {
            origin: origin.to_string(),
            message,
        };
        let first = frames
            .first()
            .ok_or_else(|| invalid("a video needs at least one frame".into()))?;
        if !(fps.is_finite() && fps > 0.0) {
            return Err(invalid(format!("fps must be a positive number, got {fps}")));
        }
        let (h0, w0) = (first.height() as usize, first.width() as usize);
        if let Some((i, f)) = frames
            .iter()
            .enumerate()
            .find(|(_, f)| (f.height() as usize, f.width() as usize) != (h0, w0))
        {
            return Err(invalid(format!(
                "frame {i} is {}x{}, frame 0 is {w0}x{h0}; all frames must have one size",
                f.width(),
                f.height()
            )));
        }
        let (height, width) = s.target_size(h0, w0, overrides, origin)?;
        let resized: Vec<Vec<u8>> = frames
            .iter()
            .map(|f| match s.filter {
                Some(filter) if (h0, w0) != (height, width) => {
                    resize_rgb8_torch(f.as_raw(), w0, h0, width, height, filter)
                }
                _ => f.as_raw().clone(),
            })
            .collect();
        let t = s.temporal_patch_size;
        let mut refs: Vec<&[u8]> = resized.iter().map(Vec::as_slice).collect();
        // `patchify`: pad to a multiple of T by repeating the last frame.
        let last = *refs.last().expect("at least one frame was checked above");
        while !refs.len().is_multiple_of(t) {
            refs.push(last);
        }
        let lut = s.lookup(NormalizeOrder::Fused);
        let grid_t = refs.len() / t;
        Ok(VideoInput {
            input: VisionInput {
                pixel_values: patchify(&refs, height, width, s, &lut),
                row_len: s.row_len(),
                grid_thw: vec![[grid_t, height / s.patch_size, width / s.patch_size]],
            },
            second_per_grid: t as f64 / fps,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(value: u8, w: u32, h: u32) -> RgbImage {
        RgbImage::from_pixel(w, h, image::Rgb([value, value, value]))
    }

    #[test]
    fn odd_count_repeats_the_last_frame() {
        let p = VideoProcessor::default();
        let frames: Vec<RgbImage> = (0..3).map(|i| frame(i * 100, 168, 112)).collect();
        let v = p
            .preprocess(&frames, 2.0, PixelBounds::default(), "clip")
            .unwrap();
        // SPEC: a 168×112 frame becomes 392×280 with the Omni video bounds.
        assert_eq!(v.input.grid_thw, vec![[2, 20, 28]]);
        assert_eq!(v.second_per_grid, 1.0);
        assert_eq!(v.temporal_step_times_s(), vec![0.0, 1.0]);
        // Second temporal step: frame 2 in both temporal slots of every row.
        let row_len = v.input.row_len;
        let rows_per_step = 20 * 28;
        let row = &v.input.pixel_values[rows_per_step * row_len..(rows_per_step + 1) * row_len];
        let half = 14 * 14;
        assert_eq!(row[0], row[half]);
        let first = &v.input.pixel_values[..row_len];
        assert_ne!(first[0], first[half], "frames 0 and 1 differ");
    }

    #[test]
    fn frames_must_share_a_size_and_fps_must_be_positive() {
        let p = VideoProcessor::default();
        let err = p
            .preprocess(
                &[frame(0, 56, 56), frame(0, 28, 56)],
                2.0,
                PixelBounds::default(),
                "clip",
            )
            .unwrap_err();
        assert!(err.to_string().contains("frame 1"), "{err}");
        let err = p
            .preprocess(&[frame(0, 56, 56)], 0.0, PixelBounds::default(), "clip")
            .unwrap_err();
        assert!(err.to_string().contains("fps"), "{err}");
        assert!(p
            .preprocess(&[], 2.0, PixelBounds::default(), "clip")
            .is_err());
    }

    #[test]
    fn fps_from_even_timestamps() {
        let fps = fps_from_timestamps(&[0.0, 1.0 / 12.0, 2.0 / 12.0, 0.25]).unwrap();
        assert!((fps - 12.0).abs() < 1e-9);
        assert!(fps_from_timestamps(&[0.0, 0.1, 0.5]).is_err());
        assert!(fps_from_timestamps(&[1.0]).is_err());
    }
}
