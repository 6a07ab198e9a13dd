//! A port of PIL's `ImagingResample` (libImaging/Resample.c) for 8-bit RGB: the separable convolution
//! behind `Image.resize(size, resample)`.
//!
//! The filter support is scaled by the downscale factor (antialiasing), coefficients are computed in
//! f64, normalised, then quantised to 22 fractional bits; each pass accumulates in i32 and rounds and
//! clamps to u8; the pass order follows Pillow 13's rule. With the same arithmetic the output is
//! bit-identical to PIL's.

/// PIL's resampling filters (`PIL.Image.Resampling`), by their integer codes in processor configs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Filter {
    Lanczos,
    Bilinear,
    Bicubic,
    Box,
    Hamming,
    Mks2013,
    Mks2021,
}

impl Filter {
    /// The filter for a PIL resample code; `None` for NEAREST (0) and unknown codes.
    pub fn from_pil_code(code: i64) -> Option<Self> {
        match code {
            1 => Some(Filter::Lanczos),
            2 => Some(Filter::Bilinear),
            3 => Some(Filter::Bicubic),
            4 => Some(Filter::Box),
            5 => Some(Filter::Hamming),
            6 => Some(Filter::Mks2013),
            7 => Some(Filter::Mks2021),
            _ => None,
        }
    }

    fn support(self) -> f64 {
        match self {
            Filter::Box => 0.5,
            Filter::Bilinear | Filter::Hamming => 1.0,
            Filter::Bicubic => 2.0,
            Filter::Lanczos => 3.0,
            Filter::Mks2013 => 2.5,
            Filter::Mks2021 => 4.5,
        }
    }

    fn weight(self, x: f64) -> f64 {
        match self {
            Filter::Box => {
                if x > -0.5 && x <= 0.5 {
                    1.0
                } else {
                    0.0
                }
            }
            Filter::Bilinear => {
                let x = x.abs();
                if x < 1.0 {
                    1.0 - x
                } else {
                    0.0
                }
            }
            Filter::Hamming => {
                let x = x.abs();
                if x == 0.0 {
                    1.0
                } else if x >= 1.0 {
                    0.0
                } else {
                    let x = x * std::f64::consts::PI;
                    // PIL writes the constants as C floats.
                    x.sin() / x * (0.54f32 as f64 + 0.46f32 as f64 * x.cos())
                }
            }
            Filter::Bicubic => {
                const A: f64 = -0.5;
                let x = x.abs();
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
            Filter::Lanczos => {
                if (-3.0..3.0).contains(&x) {
                    sinc(x) * sinc(x / 3.0)
                } else {
                    0.0
                }
            }
            Filter::Mks2013 => mks_2013(x.abs()),
            Filter::Mks2021 => mks_2021(x.abs()),
        }
    }
}

/// Magic Kernel Sharp 2013 (johncostella.com/magic), as Pillow writes it.
fn mks_2013(x: f64) -> f64 {
    if x < 0.5 {
        17.0 / 16.0 - 7.0 / 4.0 * x.powi(2)
    } else if x < 1.5 {
        (1.0 - x) * (7.0 / 4.0 - x)
    } else if x < 2.5 {
        -1.0 / 8.0 * (x - 5.0 / 2.0).powi(2)
    } else {
        0.0
    }
}

/// Magic Kernel Sharp 2021, as Pillow writes it.
fn mks_2021(x: f64) -> f64 {
    if x < 0.5 {
        577.0 / 576.0 - 239.0 / 144.0 * x.powi(2)
    } else if x < 1.5 {
        35.0 / 36.0 * (x - 1.0) * (x - 239.0 / 140.0)
    } else if x < 2.5 {
        1.0 / 6.0 * (x - 2.0) * (65.0 / 24.0 - x)
    } else if x < 3.5 {
        1.0 / 36.0 * (x - 3.0) * (x - 15.0 / 4.0)
    } else if x < 4.5 {
        -1.0 / 288.0 * (x - 9.0 / 2.0).powi(2)
    } else {
        0.0
    }
}

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let x = x * std::f64::consts::PI;
        x.sin() / x
    }
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

/// How the f64 weights become fixed point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Quantisation {
    /// PIL: 22 fractional bits.
    Pil,
    /// torch (`_compute_indices_int16_weights_aa`): the most bits that keep the largest weight
    /// below 2^15, at most 22.
    TorchInt16,
}

/// Per output pixel: first input index, tap count, and `ksize` fixed-point weights with
/// `precision` fractional bits.
struct Coefficients {
    ksize: usize,
    precision: u32,
    bounds: Vec<(usize, usize)>,
    weights: Vec<i32>,
}

impl Coefficients {
    /// `clip8`: add half, drop the fraction (arithmetic shift = floor), clamp to u8.
    #[inline]
    fn rounding(&self) -> i32 {
        1 << (self.precision - 1)
    }

    #[inline]
    fn clip8(&self, acc: i32) -> u8 {
        (acc >> self.precision).clamp(0, 255) as u8
    }
}

/// `precompute_coeffs` + `normalize_coeffs_8bpc` for the whole input range (box = 0..in_size);
/// torch's `_compute_weights_aa` computes the same f64 weights.
fn precompute_coeffs(
    in_size: usize,
    out_size: usize,
    filter: Filter,
    quantisation: Quantisation,
) -> Coefficients {
    // PIL takes the box as C floats; for integer sizes the difference is exact.
    let scale = (in_size as f32 - 0.0f32) as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = filter.support() * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut normalised = vec![0f64; out_size * ksize];
    let mut k = vec![0f64; ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C's (int) cast truncates toward zero; negatives are clamped to 0 right after.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let taps = xmax.saturating_sub(xmin);
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(taps) {
            let w = filter.weight((x as f64 + xmin as f64 - center + 0.5) * ss);
            *kx = w;
            ww += w;
        }
        let row = &mut normalised[xx * ksize..(xx + 1) * ksize];
        for (x, kx) in k.iter().enumerate().take(taps) {
            row[x] = if ww != 0.0 { kx / ww } else { *kx };
        }
        bounds.push((xmin, taps));
    }
    let precision = match quantisation {
        Quantisation::Pil => PRECISION_BITS,
        Quantisation::TorchInt16 => {
            let w_max = normalised.iter().copied().fold(normalised[0], f64::max);
            (0..22)
                .find(|p| (0.5 + w_max * f64::from(1u32 << (p + 1))) as i32 >= 1 << 15)
                .unwrap_or(22)
        }
    };
    let weights = normalised
        .iter()
        .map(|&w| {
            let scaled = w * f64::from(1u32 << precision);
            if w < 0.0 {
                (-0.5 + scaled) as i32
            } else {
                (0.5 + scaled) as i32
            }
        })
        .collect();
    Coefficients {
        ksize,
        precision,
        bounds,
        weights,
    }
}

/// The callers' invariants (the processors size both images): a whole RGB8 buffer, no empty side.
fn check_sizes(pixels: &[u8], width: usize, height: usize, out_width: usize, out_height: usize) {
    assert_eq!(
        pixels.len(),
        width * height * 3,
        "RGB8 buffer of width·height·3 bytes"
    );
    assert!(
        width > 0 && height > 0 && out_width > 0 && out_height > 0,
        "resize sizes are positive"
    );
}

/// Resizes interleaved RGB8 (`width`×`height`) to `out_width`×`out_height` like PIL's
/// `Image.resize((out_width, out_height), filter)` on an RGB image.
pub fn resize_rgb8(
    pixels: &[u8],
    width: usize,
    height: usize,
    out_width: usize,
    out_height: usize,
    filter: Filter,
) -> Vec<u8> {
    check_sizes(pixels, width, height, out_width, out_height);
    let need_horizontal = out_width != width;
    let need_vertical = out_height != height;
    if !need_horizontal && !need_vertical {
        return pixels.to_vec();
    }
    let vertical = precompute_coeffs(height, out_height, filter, Quantisation::Pil);
    let horizontal = || precompute_coeffs(width, out_width, filter, Quantisation::Pil);
    if !need_vertical {
        return horizontal_pass(pixels, width, 0, height, &horizontal());
    }
    if !need_horizontal {
        return vertical_pass(pixels, width, 0, &vertical);
    }
    // Pillow ≥ 10 runs the vertical pass first when the height shrinks more than twice as much as
    // the width; the u8 rounding between passes makes the order visible.
    let (dh, dw) = (
        height as i64 - out_height as i64,
        width as i64 - out_width as i64,
    );
    let horizontal_first = !(dh > 0 && dh > dw * 2);
    if !horizontal_first {
        let temp = vertical_pass(pixels, width, 0, &vertical);
        return horizontal_pass(&temp, width, 0, out_height, &horizontal());
    }
    // Only the input rows the vertical pass will read.
    let first_row = vertical.bounds[0].0;
    let (last_start, last_taps) = vertical.bounds[out_height - 1];
    let last_row = last_start + last_taps;
    let temp = horizontal_pass(pixels, width, first_row, last_row, &horizontal());
    vertical_pass(&temp, out_width, first_row, &vertical)
}

/// Resizes interleaved RGB8 like torch's `interpolate(antialias=True)` on a u8 tensor
/// (`upsample_avx_bilinear_bicubic_uint8`, the kernel torchvision's `resize` runs on CPUs with AVX2),
/// for the bicubic and bilinear filters.
pub fn resize_rgb8_torch(
    pixels: &[u8],
    width: usize,
    height: usize,
    out_width: usize,
    out_height: usize,
    filter: Filter,
) -> Vec<u8> {
    check_sizes(pixels, width, height, out_width, out_height);
    let mut out = std::borrow::Cow::Borrowed(pixels);
    if out_width != width {
        let c = precompute_coeffs(width, out_width, filter, Quantisation::TorchInt16);
        out = horizontal_pass(&out, width, 0, height, &c).into();
    }
    if out_height != height {
        let c = precompute_coeffs(height, out_height, filter, Quantisation::TorchInt16);
        out = vertical_pass(&out, out_width, 0, &c).into();
    }
    out.into_owned()
}

/// `ImagingResampleHorizontal_8bpc` over input rows `first_row..last_row`.
fn horizontal_pass(
    pixels: &[u8],
    width: usize,
    first_row: usize,
    last_row: usize,
    coeffs: &Coefficients,
) -> Vec<u8> {
    let out_width = coeffs.bounds.len();
    let rows = last_row - first_row;
    let mut out = vec![0u8; rows * out_width * 3];
    for (row_out, row_in) in out
        .chunks_exact_mut(out_width * 3)
        .zip(pixels[first_row * width * 3..].chunks_exact(width * 3))
    {
        for (xx, px) in row_out.chunks_exact_mut(3).enumerate() {
            let (xmin, taps) = coeffs.bounds[xx];
            let k = &coeffs.weights[xx * coeffs.ksize..xx * coeffs.ksize + taps];
            let src = &row_in[xmin * 3..(xmin + taps) * 3];
            let half = coeffs.rounding();
            let (mut r, mut g, mut b) = (half, half, half);
            for (w, s) in k.iter().zip(src.chunks_exact(3)) {
                r += i32::from(s[0]) * w;
                g += i32::from(s[1]) * w;
                b += i32::from(s[2]) * w;
            }
            px.copy_from_slice(&[coeffs.clip8(r), coeffs.clip8(g), coeffs.clip8(b)]);
        }
    }
    out
}

/// `ImagingResampleVertical_8bpc`; `row_offset` is the input row that `pixels` starts at. Integer
/// sums are exact, so accumulating a whole row per tap gives PIL's result in a cache-friendly order.
fn vertical_pass(pixels: &[u8], width: usize, row_offset: usize, coeffs: &Coefficients) -> Vec<u8> {
    let stride = width * 3;
    let mut out = vec![0u8; coeffs.bounds.len() * stride];
    let mut acc = vec![0i32; stride];
    for (yy, row_out) in out.chunks_exact_mut(stride).enumerate() {
        let (ymin, taps) = coeffs.bounds[yy];
        let k = &coeffs.weights[yy * coeffs.ksize..yy * coeffs.ksize + taps];
        acc.fill(coeffs.rounding());
        for (y, w) in k.iter().enumerate() {
            let start = (ymin + y - row_offset) * stride;
            for (a, &s) in acc.iter_mut().zip(&pixels[start..start + stride]) {
                *a += i32::from(s) * w;
            }
        }
        for (o, &a) in row_out.iter_mut().zip(&acc) {
            *o = coeffs.clip8(a);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coefficients_sum_to_one_in_fixed_point() {
        for (inp, out) in [(1600, 1596), (900, 896), (168, 392), (7, 3), (1, 56)] {
            let c = precompute_coeffs(inp, out, Filter::Bicubic, Quantisation::Pil);
            for xx in 0..out {
                let (_, taps) = c.bounds[xx];
                let sum: i64 = c.weights[xx * c.ksize..xx * c.ksize + taps]
                    .iter()
                    .map(|&w| i64::from(w))
                    .sum();
                assert!(
                    (sum - (1 << PRECISION_BITS)).abs() <= taps as i64,
                    "{inp}->{out} at {xx}"
                );
            }
        }
    }

    #[test]
    fn constant_image_stays_constant() {
        let px: Vec<u8> = [12u8, 200, 99].repeat(5 * 3);
        let out = resize_rgb8(&px, 5, 3, 56, 28, Filter::Bicubic);
        assert_eq!(out.len(), 56 * 28 * 3);
        assert!(out.chunks_exact(3).all(|p| p == [12, 200, 99]));
    }

    #[test]
    fn same_size_is_identity() {
        let px: Vec<u8> = (0..4 * 2 * 3).map(|v| (v * 7) as u8).collect();
        assert_eq!(resize_rgb8(&px, 4, 2, 4, 2, Filter::Bicubic), px);
    }
}
