//! The Qwen2-VL image processor, as transformers' PIL backend (`image_processing_pil_qwen2_vl.py::
//! Qwen2VLImageProcessorPil`) runs it: smart resize to multiples of patch × merge, PIL bicubic resize,
//! rescale by 1/255, normalise with the CLIP mean/std, and flatten into patch rows in merge-block order.
//!
//! Settings come from the checkpoint's image processor section (flat `preprocessor_config.json` keys
//! `min_pixels`/`max_pixels` or transformers 5's `size.shortest_edge`/`longest_edge`), falling back to the
//! class defaults; a request may override the pixel bounds.

use std::path::Path;

use candle_core::{Device, Tensor};
use serde_json::Value;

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

/// Flattened patches and their grids, as the processor returns them (`pixel_values` + `image_grid_thw`,
/// or `pixel_values_videos` + `video_grid_thw`).
#[derive(Debug, Clone, PartialEq)]
pub struct VisionInput {
    /// `rows() × row_len` values, row-major.
    pub pixel_values: Vec<f32>,
    /// C · T · P · P.
    pub row_len: usize,
    pub grid_thw: Vec<[usize; 3]>,
}

impl VisionInput {
    pub fn rows(&self) -> usize {
        self.grid_thw.iter().map(|g| g[0] * g[1] * g[2]).sum()
    }

    /// Placeholder tokens per image/video after the spatial merge (`t·h·w / merge²`).
    pub fn token_counts(&self, merge_size: usize) -> Vec<usize> {
        self.grid_thw
            .iter()
            .map(|g| g[0] * g[1] * g[2] / (merge_size * merge_size))
            .collect()
    }

    /// Appends another input's patches (several images in one request).
    pub fn append(&mut self, other: VisionInput) {
        assert_eq!(
            self.row_len, other.row_len,
            "patch rows of one processor have one length"
        );
        self.pixel_values.extend(other.pixel_values);
        self.grid_thw.extend(other.grid_thw);
    }

    /// `pixel_values` as an f32 tensor of shape (rows, row_len).
    pub fn to_tensor(&self, device: &Device) -> Result<Tensor, VisionError> {
        Tensor::from_slice(&self.pixel_values, (self.rows(), self.row_len), device).map_err(
            |source| VisionError::Tensor {
                origin: "pixel_values".into(),
                source,
            },
        )
    }

    /// Grids as i64 rows (the dump contract's `image_grid_thw` / `video_grid_thw`).
    pub fn grid_thw_i64(&self) -> Vec<i64> {
        self.grid_thw.iter().flatten().map(|&v| v as i64).collect()
    }
}

/// transformers' `smart_resize`: the (height, width) to resize to — multiples of `factor` whose area
/// lies in `[min_pixels, max_pixels]`, keeping the aspect ratio. Python's `round` is round-half-even.
pub fn smart_resize(
    height: usize,
    width: usize,
    factor: usize,
    min_pixels: usize,
    max_pixels: usize,
) -> Result<(usize, usize), VisionError> {
    let (h, w, f) = (height as f64, width as f64, factor as f64);
    let ratio = h.max(w) / h.min(w);
    if ratio > 200.0 || height == 0 || width == 0 {
        return Err(VisionError::AspectRatio {
            origin: "smart_resize".into(),
            width,
            height,
            ratio,
        });
    }
    let mut h_bar = (h / f).round_ties_even() as usize * factor;
    let mut w_bar = (w / f).round_ties_even() as usize * factor;
    if h_bar * w_bar > max_pixels {
        let beta = (h * w / max_pixels as f64).sqrt();
        h_bar = factor.max((h / beta / f).floor() as usize * factor);
        w_bar = factor.max((w / beta / f).floor() as usize * factor);
    } else if h_bar * w_bar < min_pixels {
        let beta = (min_pixels as f64 / (h * w)).sqrt();
        h_bar = (h * beta / f).ceil() as usize * factor;
        w_bar = (w * beta / f).ceil() as usize * factor;
    }
    Ok((h_bar, w_bar))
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
            if height % factor != 0 || width % factor != 0 {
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

/// Flattens frames (interleaved RGB8, all `height`×`width`, count a multiple of T) into patch rows:
/// temporal step major, then 2×2 merge blocks in raster order, the block's patches in (row, col)
/// order; each row C × T × P × P (`patchify` of both transformers processors).
pub(crate) fn patchify(
    frames: &[&[u8]],
    height: usize,
    width: usize,
    settings: &PatchSettings,
    lut: &[[f32; 256]; 3],
) -> Vec<f32> {
    let (p, m, t) = (
        settings.patch_size,
        settings.merge_size,
        settings.temporal_patch_size,
    );
    assert!(
        frames.len() % t == 0,
        "frame count is a multiple of temporal_patch_size"
    );
    assert!(
        height % (p * m) == 0 && width % (p * m) == 0,
        "frame sides are multiples of patch_size·merge_size"
    );
    let (gh, gw) = (height / p, width / p);
    let mut out = Vec::with_capacity(frames.len() / t * gh * gw * settings.row_len());
    for step in frames.chunks_exact(t) {
        for bh in 0..gh / m {
            for bw in 0..gw / m {
                for mh in 0..m {
                    for mw in 0..m {
                        let (y0, x0) = ((bh * m + mh) * p, (bw * m + mw) * p);
                        for (c, table) in lut.iter().enumerate() {
                            for frame in step {
                                for y in y0..y0 + p {
                                    let row =
                                        &frame[(y * width + x0) * 3..(y * width + x0 + p) * 3];
                                    out.extend(row.chunks_exact(3).map(|px| table[px[c] as usize]));
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

/// The image processor configured from a checkpoint (`Qwen2VLImageProcessorPil`).
#[derive(Debug, Clone, PartialEq)]
pub struct ImageProcessor {
    pub(crate) settings: PatchSettings,
}

impl Default for ImageProcessor {
    fn default() -> Self {
        Self::from_config(&Value::Object(Default::default()), "defaults")
            .expect("the class defaults are valid settings")
    }
}

impl ImageProcessor {
    /// Class defaults of `Qwen2VLImageProcessorPil`: 56·56 to 28·28·1280 pixels.
    pub const DEFAULT_BOUNDS: (usize, usize) = (56 * 56, 28 * 28 * 1280);

    /// From the raw `image_processor` section (`config::load_processor_sections`).
    pub fn from_config(section: &Value, origin: &str) -> Result<Self, VisionError> {
        Ok(Self {
            settings: PatchSettings::from_json(section, Self::DEFAULT_BOUNDS, origin)?,
        })
    }

    /// From a checkpoint directory's processor files.
    pub fn from_model_dir(dir: &Path) -> Result<Self, VisionError> {
        let sections = load_sections(dir)?;
        Self::from_config(&sections.image_processor, &dir.display().to_string())
    }

    pub fn merge_size(&self) -> usize {
        self.settings.merge_size
    }

    pub fn patch_size(&self) -> usize {
        self.settings.patch_size
    }

    /// (height, width) an image of this size is resized to.
    pub fn target_size(
        &self,
        height: usize,
        width: usize,
        overrides: PixelBounds,
    ) -> Result<(usize, usize), VisionError> {
        self.settings.target_size(height, width, overrides, "image")
    }

    /// One image → its patch rows and grid `(1, h/P, w/P)`; `origin` names it in errors.
    pub fn preprocess(
        &self,
        image: &RgbImage,
        overrides: PixelBounds,
        origin: &str,
    ) -> Result<VisionInput, VisionError> {
        let s = &self.settings;
        let (h0, w0) = (image.height() as usize, image.width() as usize);
        let (height, width) = s.target_size(h0, w0, overrides, origin)?;
        let resized = s.resize(image, height, width);
        let lut = s.lookup(NormalizeOrder::RescaleThenNormalize);
        // An image is one frame repeated over the temporal patch.
        let frames = vec![resized.as_slice(); s.temporal_patch_size];
        Ok(VisionInput {
            pixel_values: patchify(&frames, height, width, s, &lut),
            row_len: s.row_len(),
            grid_thw: vec![[1, height / s.patch_size, width / s.patch_size]],
        })
    }

    /// Several images of one request, concatenated in order.
    pub fn preprocess_all(
        &self,
        images: &[(RgbImage, String)],
        overrides: PixelBounds,
    ) -> Result<VisionInput, VisionError> {
        let mut all = VisionInput {
            pixel_values: Vec::new(),
            row_len: self.settings.row_len(),
            grid_thw: Vec::new(),
        };
        for (image, origin) in images {
            all.append(self.preprocess(image, overrides, origin)?);
        }
        Ok(all)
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

    #[test]
    fn smart_resize_matches_python() {
        // Values computed with transformers' smart_resize.
        // Bounds of the released preprocessor_config.json.
        let (f, min, max) = (28, 3136, 12845056);
        assert_eq!(smart_resize(900, 1600, f, min, max).unwrap(), (896, 1596));
        assert_eq!(smart_resize(1, 1, f, min, max).unwrap(), (56, 56));
        // Banker's rounding: 42/28 = 1.5 → 2, 70/28 = 2.5 → 2.
        assert_eq!(smart_resize(42, 70, f, min, max).unwrap(), (56, 56));
        assert_eq!(
            smart_resize(112, 168, f, 100352, 602112).unwrap(),
            (280, 392)
        );
        assert_eq!(smart_resize(4000, 6000, f, min, max).unwrap(), (2912, 4368));
        assert!(matches!(
            smart_resize(10, 2100, f, min, max),
            Err(VisionError::AspectRatio { .. })
        ));
    }

    #[test]
    fn lookup_matches_numpy_arithmetic() {
        let p = ImageProcessor::default();
        let lut = p.settings.lookup(NormalizeOrder::RescaleThenNormalize);
        // numpy: (np.float32(np.float64(128) / 255) - np.float32(mean)) / np.float32(std)
        let x = (128f64 * (1.0 / 255.0)) as f32;
        assert_eq!(lut[0][128], (x - CLIP_MEAN[0] as f32) / CLIP_STD[0] as f32);
        assert_eq!(lut[2][0], (0f32 - CLIP_MEAN[2] as f32) / CLIP_STD[2] as f32);
    }

    #[test]
    fn patch_rows_are_merge_block_major() {
        // A 56×28 image (grid 4×2): value = y·1000 + x in the red channel, no normalisation.
        let settings = PatchSettings::from_json(
            &serde_json::json!({"do_normalize": false, "do_rescale": false, "do_resize": false}),
            ImageProcessor::DEFAULT_BOUNDS,
            "t",
        )
        .unwrap();
        let (h, w) = (56usize, 28usize);
        let mut px = vec![0u8; h * w * 3];
        for y in 0..h {
            for x in 0..w {
                px[(y * w + x) * 3] = ((y / 14) * 2 + x / 14) as u8; // patch id in raster order
            }
        }
        let lut = settings.lookup(NormalizeOrder::RescaleThenNormalize);
        let rows = patchify(&[&px, &px], h, w, &settings, &lut);
        let row_len = settings.row_len();
        assert_eq!(rows.len(), 8 * row_len);
        let ids: Vec<f32> = rows.chunks_exact(row_len).map(|r| r[0]).collect();
        // Blocks (0,0) then (1,0); inside each, (0,0) (0,1) (1,0) (1,1).
        assert_eq!(ids, vec![0., 1., 2., 3., 4., 5., 6., 7.]);
    }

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
