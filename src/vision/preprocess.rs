//! The Qwen2-VL image processor, as transformers' PIL backend (`image_processing_pil_qwen2_vl.py::
//! Qwen2VLImageProcessorPil`) runs it: smart resize to multiples of patch × merge, PIL bicubic resize,
//! rescale by 1/255, normalise with the CLIP mean/std, and flatten into patch rows in merge-block order.

use std::path::Path;

use candle_core::{Device, Tensor};
use serde_json::Value;

use super::settings::{load_sections, NormalizeOrder, PatchSettings};
use super::{PixelBounds, RgbImage, VisionError};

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
        frames.len().is_multiple_of(t),
        "frame count is a multiple of temporal_patch_size"
    );
    assert!(
        height.is_multiple_of(p * m) && width.is_multiple_of(p * m),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::settings::{CLIP_MEAN, CLIP_STD};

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
        // A 56×28 image (grid 4×2) whose red channel holds each patch's raster index, no normalisation.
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
}
