//! Time-scale modification by WSOLA (Verhelst & Roelands, 1993) and band-limited resampling by an
//! arbitrary ratio: together a pitch shift that keeps the duration, or a tempo change that keeps the
//! pitch (speech keeps its words either way).

use super::stft::hann;

/// WSOLA settings, in seconds so they scale with the sample rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WsolaConfig {
    /// Frame length (Hann window, 50 % overlap on the output side).
    pub frame_s: f64,
    /// How far from its nominal position an analysis frame may move to line up with the previous one.
    pub tolerance_s: f64,
}

impl Default for WsolaConfig {
    fn default() -> Self {
        Self {
            frame_s: 0.032,
            tolerance_s: 0.012,
        }
    }
}

/// Stretches `x` in time by `factor` (output length ≈ len·factor; > 1 slower) without changing pitch.
///
/// Each output frame (hop N/2) is taken from the input near its nominal position (hop N/(2·factor)),
/// shifted within ± tolerance to the offset whose cross-correlation with the natural continuation of
/// the previous frame is largest, then overlap-added under a Hann window and normalised by the window
/// sum.
pub fn wsola(x: &[f32], sample_rate_hz: u32, factor: f64, cfg: &WsolaConfig) -> Vec<f32> {
    let sr = sample_rate_hz as f64;
    let n = ((cfg.frame_s * sr).round() as usize).max(8) & !1;
    let hs = n / 2;
    let tol = (cfg.tolerance_s * sr).round() as usize;
    let out_len = (x.len() as f64 * factor).round() as usize;
    if x.is_empty() || out_len == 0 {
        return Vec::new();
    }
    // Zero padding on both sides lets every frame and search window stay inside the buffer.
    let pad = n + tol;
    let mut padded = vec![0.0f32; pad];
    padded.extend_from_slice(x);
    padded.extend(std::iter::repeat_n(0.0, 2 * pad + n));
    let window = hann(n);
    let mut out = vec![0.0f64; out_len + n];
    let mut weight = vec![0.0f64; out_len + n];
    let mut prev: Option<usize> = None;
    let mut k = 0;
    while k * hs < out_len {
        let nominal = pad + ((k * hs) as f64 / factor).round() as usize;
        let pos = match prev {
            None => nominal,
            Some(p) => best_offset(&padded, p + hs, nominal, tol, n),
        };
        let frame = &padded[pos..pos + n];
        let base = k * hs;
        for j in 0..n {
            out[base + j] += (window[j] * frame[j]) as f64;
            weight[base + j] += window[j] as f64;
        }
        prev = Some(pos);
        k += 1;
    }
    out.truncate(out_len);
    out.iter()
        .zip(&weight)
        .map(|(&v, &w)| if w > 1e-3 { (v / w) as f32 } else { v as f32 })
        .collect()
}

/// The start in `nominal ± tol` whose frame correlates best with the frame at `target`.
fn best_offset(x: &[f32], target: usize, nominal: usize, tol: usize, n: usize) -> usize {
    let reference = &x[target..target + n];
    let lo = nominal.saturating_sub(tol);
    let hi = (nominal + tol).min(x.len() - n);
    (lo..=hi)
        .map(|pos| {
            let score: f32 = x[pos..pos + n]
                .iter()
                .zip(reference)
                .map(|(a, b)| a * b)
                .sum();
            (pos, score)
        })
        .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)))
        .map_or(nominal, |(pos, _)| pos)
}

/// Reads `x` at `t_n = n·step` for n < ⌊len/step⌋ with a Hann-windowed sinc (16 zero crossings), the
/// cut-off lowered to 1/step when `step > 1` so that reading faster does not alias. `step > 1`
/// shortens the signal and raises its pitch by `step`.
pub fn resample_by(x: &[f32], step: f64) -> Vec<f32> {
    const ZEROS: f64 = 16.0;
    let cutoff = (1.0 / step).min(1.0);
    let half = (ZEROS / cutoff).ceil() as i64;
    let out_len = (x.len() as f64 / step).floor() as usize;
    (0..out_len)
        .map(|i| {
            let t = i as f64 * step;
            let centre = t.floor() as i64;
            let mut acc = 0.0f64;
            for k in (centre - half + 1)..=(centre + half) {
                if k < 0 || k as usize >= x.len() {
                    continue;
                }
                let d = t - k as f64;
                let arg = cutoff * d;
                let sinc = if arg.abs() < 1e-12 {
                    1.0
                } else {
                    (std::f64::consts::PI * arg).sin() / (std::f64::consts::PI * arg)
                };
                let w = 0.5 + 0.5 * (std::f64::consts::PI * d / (half as f64 + 1.0)).cos();
                acc += x[k as usize] as f64 * cutoff * sinc * w;
            }
            acc as f32
        })
        .collect()
}

/// Changes tempo by `tempo` (> 1 faster) and pitch by `pitch_ratio` (> 1 higher) independently:
/// WSOLA by `pitch_ratio / tempo`, then resampling by `pitch_ratio`.
pub fn change_tempo_and_pitch(
    x: &[f32],
    sample_rate_hz: u32,
    tempo: f64,
    pitch_ratio: f64,
    cfg: &WsolaConfig,
) -> Vec<f32> {
    let stretched = wsola(x, sample_rate_hz, pitch_ratio / tempo, cfg);
    if (pitch_ratio - 1.0).abs() < 1e-12 {
        stretched
    } else {
        resample_by(&stretched, pitch_ratio)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::audio::pitch::{yin_track, YinConfig};

    fn tone(f: f64, sr: u32, seconds: f64) -> Vec<f32> {
        (0..(sr as f64 * seconds) as usize)
            .map(|i| {
                let t = i as f64 / sr as f64;
                (0.3 * (2.0 * std::f64::consts::PI * f * t).sin()
                    + 0.15 * (4.0 * std::f64::consts::PI * f * t).sin()) as f32
            })
            .collect()
    }

    fn median_f0(x: &[f32], sr: u32) -> f64 {
        let mut f: Vec<f64> = yin_track(x, sr, &YinConfig::default())
            .into_iter()
            .flatten()
            .collect();
        f.sort_by(f64::total_cmp);
        f[f.len() / 2]
    }

    #[test]
    fn wsola_keeps_pitch() {
        let sr = 16_000;
        let x = tone(200.0, sr, 1.0);
        for factor in [0.8, 1.25] {
            let y = wsola(&x, sr, factor, &WsolaConfig::default());
            assert_eq!(y.len(), (x.len() as f64 * factor).round() as usize);
            let f0 = median_f0(&y[1600..y.len() - 1600], sr);
            assert!((f0 - 200.0).abs() < 2.0, "{factor}: {f0}");
        }
    }

    #[test]
    fn pitch_shift_keeps_duration() {
        let sr = 16_000;
        let x = tone(200.0, sr, 1.0);
        let ratio = 2f64.powf(3.0 / 12.0);
        let y = change_tempo_and_pitch(&x, sr, 1.0, ratio, &WsolaConfig::default());
        assert!(
            (y.len() as f64 - x.len() as f64).abs() <= 2.0,
            "{}",
            y.len()
        );
        let f0 = median_f0(&y[1600..y.len() - 1600], sr);
        assert!((f0 / 200.0 - ratio).abs() < 0.01, "{f0}");
    }

    #[test]
    fn resampling_a_tone() {
        let x = tone(100.0, 16_000, 0.5);
        let y = resample_by(&x, 2.0);
        assert_eq!(y.len(), x.len() / 2);
        // Reading twice as fast: sample i of y is sample 2i of x.
        for i in 200..(y.len() - 200) {
            assert!((y[i] - x[2 * i]).abs() < 2e-3, "{i}: {} {}", y[i], x[2 * i]);
        }
    }
}
