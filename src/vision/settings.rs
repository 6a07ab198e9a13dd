//! Processor settings shared by images and video frames, read from a checkpoint's processor section:
//! flat `preprocessor_config.json` keys (`min_pixels`/`max_pixels`) or transformers 5's nested
//! `size.shortest_edge`/`longest_edge`, falling back to the class defaults; a request may override the
//! pixel bounds.

use std::path::Path;

use serde_json::Value;

use super::preprocess::smart_resize;
use super::resample::{resize_rgb8, Filter};
use super::{RgbImage, VisionError};

/// OpenAI CLIP normalisation (`image_utils.OPENAI_CLIP_MEAN` / `OPENAI_CLIP_STD`).
pub const CLIP_MEAN: [f64; 3] = [0.48145466, 0.4578275, 0.40821073];
pub const CLIP_STD: [f64; 3] = [0.26862954, 0.26130258, 0.27577711];
/// Per-request overrides of the processor's pixel budget (`min_pixels` / `max_pixels`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PixelBounds {
    pub min_pixels: Option<usize>,
    pub max_pixels: Option<usize>,
}
/// How rescale and normalisation are computed; the two transformers backends round differently.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum NormalizeOrder {
    /// PIL/NumPy backend: `f32(u8 · f64 scale)`, then `(x − mean) / std` in f32.
    RescaleThenNormalize,
    /// Torchvision backend (`_fuse_mean_std_and_rescale_factor`): `(f32(u8) − mean/scale) / (std/scale)`.
    Fused,
}

/// The processor settings shared by images and video frames.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PatchSettings {
    pub min_pixels: usize,
    pub max_pixels: usize,
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub merge_size: usize,
    /// `None` when `do_resize` is false.
    pub filter: Option<Filter>,
    /// `None` when `do_rescale` is false.
    pub rescale_factor: Option<f64>,
    /// `None` when `do_normalize` is false.
    pub mean_std: Option<([f64; 3], [f64; 3])>,
}

impl PatchSettings {
    /// Reads a processor section on top of `defaults`; `(min, max)` default pixel bounds.
    pub fn from_json(
        section: &Value,
        default_bounds: (usize, usize),
        origin: &str,
    ) -> Result<Self, VisionError> {
        let cfg = ConfigReader { section, origin };
        let (mut min_pixels, mut max_pixels) = default_bounds;
        // As the processor's __init__: `size` first, then the legacy keys win.
        if let Some(size) = section.get("size").filter(|s| !s.is_null()) {
            let size_cfg = ConfigReader {
                section: size,
                origin,
            };
            min_pixels = size_cfg.usize("shortest_edge")?.unwrap_or(min_pixels);
            max_pixels = size_cfg.usize("longest_edge")?.unwrap_or(max_pixels);
        }
        min_pixels = cfg.usize("min_pixels")?.unwrap_or(min_pixels);
        max_pixels = cfg.usize("max_pixels")?.unwrap_or(max_pixels);
        let filter = if cfg.bool("do_resize")?.unwrap_or(true) {
            let code = cfg.int("resample")?.unwrap_or(3);
            Some(Filter::from_pil_code(code).ok_or_else(|| {
                cfg.invalid(
                    "resample",
                    format!("PIL filter {code} is not supported (1–7; NEAREST is not)"),
                )
            })?)
        } else {
            None
        };
        let rescale_factor = if cfg.bool("do_rescale")?.unwrap_or(true) {
            Some(cfg.float("rescale_factor")?.unwrap_or(1.0 / 255.0))
        } else {
            None
        };
        let mean_std = if cfg.bool("do_normalize")?.unwrap_or(true) {
            Some((
                cfg.triple("image_mean")?.unwrap_or(CLIP_MEAN),
                cfg.triple("image_std")?.unwrap_or(CLIP_STD),
            ))
        } else {
            None
        };
        let settings = Self {
            min_pixels,
            max_pixels,
            patch_size: cfg.usize("patch_size")?.unwrap_or(14),
            temporal_patch_size: cfg.usize("temporal_patch_size")?.unwrap_or(2),
            merge_size: cfg.usize("merge_size")?.unwrap_or(2),
            filter,
            rescale_factor,
            mean_std,
        };
        for (field, v) in [
            ("patch_size", settings.patch_size),
            ("temporal_patch_size", settings.temporal_patch_size),
            ("merge_size", settings.merge_size),
        ] {
            if v == 0 {
                return Err(cfg.invalid(field, "must be positive".into()));
            }
        }
        if let Some((_, std)) = settings.mean_std {
            if std.contains(&0.0) {
                return Err(cfg.invalid("image_std", "contains 0".into()));
            }
        }
        settings.bounds(PixelBounds::default(), origin)?;
        Ok(settings)
    }

    pub fn factor(&self) -> usize {
        self.patch_size * self.merge_size
    }

    pub fn row_len(&self) -> usize {
        3 * self.temporal_patch_size * self.patch_size * self.patch_size
    }

    /// The pixel bounds with a request's overrides applied, checked as the processor checks them.
    pub fn bounds(
        &self,
        overrides: PixelBounds,
        origin: &str,
    ) -> Result<(usize, usize), VisionError> {
        let min = overrides.min_pixels.unwrap_or(self.min_pixels);
        let max = overrides.max_pixels.unwrap_or(self.max_pixels);
        let invalid = |field: &str, message: String| VisionError::Config {
            origin: origin.to_string(),
            field: field.to_string(),
            message,
        };
        if min == 0 {
            return Err(invalid("min_pixels", "must be positive".into()));
        }
        if max == 0 {
            return Err(invalid("max_pixels", "must be positive".into()));
        }
        if min > max {
            return Err(invalid(
                "min_pixels",
                format!("{min} exceeds max_pixels {max}"),
            ));
        }
        Ok((min, max))
    }

    /// Target (height, width) of an input of `height`×`width`.
    pub fn target_size(
        &self,
        height: usize,
        width: usize,
        overrides: PixelBounds,
        origin: &str,
    ) -> Result<(usize, usize), VisionError> {
        let factor = self.factor();
        if self.filter.is_none() {
            if !height.is_multiple_of(factor) || !width.is_multiple_of(factor) {
                return Err(VisionError::Config {
                    origin: origin.to_string(),
                    field: "do_resize".into(),
                    message: format!(
                        "is false but {width}x{height} is not a multiple of patch_size·merge_size = {factor}"
                    ),
                });
            }
            return Ok((height, width));
        }
        let (min, max) = self.bounds(overrides, origin)?;
        smart_resize(height, width, factor, min, max).map_err(|e| match e {
            VisionError::AspectRatio {
                width,
                height,
                ratio,
                ..
            } => VisionError::AspectRatio {
                origin: origin.to_string(),
                width,
                height,
                ratio,
            },
            other => other,
        })
    }

    /// Resizes an RGB image to (height, width) with the configured PIL filter.
    pub fn resize(&self, image: &RgbImage, height: usize, width: usize) -> Vec<u8> {
        let (w0, h0) = (image.width() as usize, image.height() as usize);
        match self.filter {
            Some(filter) if (h0, w0) != (height, width) => {
                resize_rgb8(image.as_raw(), w0, h0, width, height, filter)
            }
            _ => image.as_raw().clone(),
        }
    }

    /// Per channel, the normalised value of each u8 level (exact: the transform is per value).
    pub fn lookup(&self, order: NormalizeOrder) -> [[f32; 256]; 3] {
        let mut lut = [[0f32; 256]; 3];
        for (c, table) in lut.iter_mut().enumerate() {
            for (v, out) in table.iter_mut().enumerate() {
                *out = self.normalize_value(v as u8, c, order);
            }
        }
        lut
    }

    fn normalize_value(&self, v: u8, channel: usize, order: NormalizeOrder) -> f32 {
        let mean_std = self
            .mean_std
            .map(|(m, s)| (m[channel] as f32, s[channel] as f32));
        match (order, self.rescale_factor, mean_std) {
            (NormalizeOrder::Fused, Some(scale), Some((mean, std))) => {
                let inv = (1.0 / scale) as f32;
                (f32::from(v) - mean * inv) / (std * inv)
            }
            (NormalizeOrder::Fused, Some(scale), None) => f32::from(v) * scale as f32,
            (NormalizeOrder::RescaleThenNormalize, Some(scale), ms) => {
                let x = (f64::from(v) * scale) as f32;
                ms.map_or(x, |(mean, std)| (x - mean) / std)
            }
            (_, None, Some((mean, std))) => (f32::from(v) - mean) / std,
            (_, None, None) => f32::from(v),
        }
    }
}
pub(crate) fn load_sections(dir: &Path) -> Result<crate::config::ProcessorSections, VisionError> {
    crate::config::load_processor_sections(dir).map_err(|e| VisionError::Config {
        origin: dir.display().to_string(),
        field: "processor config".into(),
        message: e.to_string(),
    })
}
/// Typed reads from a processor section; errors name the field.
struct ConfigReader<'a> {
    section: &'a Value,
    origin: &'a str,
}

impl ConfigReader<'_> {
    fn invalid(&self, field: &str, message: String) -> VisionError {
        VisionError::Config {
            origin: self.origin.to_string(),
            field: field.to_string(),
            message,
        }
    }

    fn get(&self, field: &str) -> Option<&Value> {
        self.section.get(field).filter(|v| !v.is_null())
    }

    fn int(&self, field: &str) -> Result<Option<i64>, VisionError> {
        self.get(field)
            .map(|v| {
                v.as_i64()
                    .ok_or_else(|| self.invalid(field, format!("expected an integer, got {v}")))
            })
            .transpose()
    }

    fn usize(&self, field: &str) -> Result<Option<usize>, VisionError> {
        self.get(field)
            .map(|v| {
                v.as_u64().map(|n| n as usize).ok_or_else(|| {
                    self.invalid(field, format!("expected a non-negative integer, got {v}"))
                })
            })
            .transpose()
    }

    fn float(&self, field: &str) -> Result<Option<f64>, VisionError> {
        self.get(field)
            .map(|v| {
                v.as_f64()
                    .filter(|x| x.is_finite() && *x > 0.0)
                    .ok_or_else(|| {
                        self.invalid(field, format!("expected a positive number, got {v}"))
                    })
            })
            .transpose()
    }

    fn bool(&self, field: &str) -> Result<Option<bool>, VisionError> {
        self.get(field)
            .map(|v| {
                v.as_bool()
                    .ok_or_else(|| self.invalid(field, format!("expected true or false, got {v}")))
            })
            .transpose()
    }

    /// A per-channel triple (a single number applies to all channels, as transformers allows).
    fn triple(&self, field: &str) -> Result<Option<[f64; 3]>, VisionError> {
        let Some(v) = self.get(field) else {
            return Ok(None);
        };
        if let Some(x) = v.as_f64() {
            return Ok(Some([x; 3]));
        }
        let values: Option<Vec<f64>> = v
            .as_array()
            .map(|a| a.iter().map(Value::as_f64).collect::<Option<Vec<f64>>>())
            .unwrap_or(None);
        match values.as_deref() {
            Some(&[a, b, c]) => Ok(Some([a, b, c])),
            _ => Err(self.invalid(field, format!("expected 3 numbers, got {v}"))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::ImageProcessor;

    #[test]
    fn config_keys_and_errors() {
        let p = ImageProcessor::from_config(
            &serde_json::json!({"size": {"shortest_edge": 100, "longest_edge": 5000}, "max_pixels": 4000}),
            "cfg",
        )
        .unwrap();
        assert_eq!((p.settings.min_pixels, p.settings.max_pixels), (100, 4000));
        let err =
            ImageProcessor::from_config(&serde_json::json!({"resample": 0}), "cfg").unwrap_err();
        assert!(err.to_string().contains("resample"), "{err}");
        let err = ImageProcessor::from_config(&serde_json::json!({"image_mean": [1, 2]}), "cfg")
            .unwrap_err();
        assert!(err.to_string().contains("image_mean"), "{err}");
        let overrides = PixelBounds {
            min_pixels: Some(10_000),
            max_pixels: Some(5_000),
        };
        let err = p.target_size(100, 100, overrides).unwrap_err();
        assert!(err.to_string().contains("min_pixels"), "{err}");
    }
}
