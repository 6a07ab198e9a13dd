//! Fundamental frequency by YIN (de Cheveigné & Kawahara, 2002): difference function, cumulative mean
//! normalisation, absolute threshold with the following local minimum, and parabolic interpolation.
//! A frame is voiced when the normalised difference dips below the threshold and the frame is not
//! silent (its RMS is within `silence_db` of the clip's loudest frame, so the decision does not move
//! when the clip is made louder or quieter).

/// Pitch-tracker settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct YinConfig {
    pub fmin_hz: f64,
    pub fmax_hz: f64,
    /// YIN's absolute threshold on the cumulative-mean-normalised difference.
    pub threshold: f64,
    pub hop_s: f64,
    /// Frames quieter than the loudest frame by more than this are unvoiced.
    pub silence_db: f64,
}

impl Default for YinConfig {
    fn default() -> Self {
        Self {
            fmin_hz: 60.0,
            fmax_hz: 500.0,
            threshold: 0.15,
            hop_s: 0.01,
            silence_db: 35.0,
        }
    }
}

impl YinConfig {
    /// Where [`yin_track`]'s frames lie: the centre of frame 0 and the hop, in seconds (frame `k`
    /// is centred at `first_centre_s + k·hop_s`).
    pub fn frame_times(&self, sample_rate_hz: u32) -> (f64, f64) {
        let sr = sample_rate_hz as f64;
        let layout = FrameLayout::new(self, sr);
        (layout.frame_len as f64 / 2.0 / sr, layout.hop as f64 / sr)
    }
}

/// Lag range, frame length and hop of a track, in samples.
struct FrameLayout {
    tau_min: usize,
    tau_max: usize,
    window: usize,
    frame_len: usize,
    hop: usize,
}

impl FrameLayout {
    fn new(cfg: &YinConfig, sr: f64) -> Self {
        let tau_min = ((sr / cfg.fmax_hz).floor() as usize).max(2);
        let tau_max = (sr / cfg.fmin_hz).ceil() as usize;
        // One period of the lowest pitch per window, as YIN's integration window.
        let window = tau_max;
        Self {
            tau_min,
            tau_max,
            window,
            frame_len: window + tau_max + 1,
            hop: ((sr * cfg.hop_s).round() as usize).max(1),
        }
    }
}

/// Per-frame F0 in Hz (`None` for unvoiced frames).
pub fn yin_track(samples: &[f32], sample_rate_hz: u32, cfg: &YinConfig) -> Vec<Option<f64>> {
    let sr = sample_rate_hz as f64;
    let FrameLayout {
        tau_min,
        tau_max,
        window,
        frame_len,
        hop,
    } = FrameLayout::new(cfg, sr);
    if samples.len() < frame_len || tau_min >= tau_max {
        return Vec::new();
    }
    let n_frames = 1 + (samples.len() - frame_len) / hop;
    let rms: Vec<f64> = (0..n_frames)
        .map(|k| {
            let w = &samples[k * hop..k * hop + window];
            (w.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / window as f64).sqrt()
        })
        .collect();
    let loudest = rms.iter().cloned().fold(0.0, f64::max);
    let floor = (loudest * 10f64.powf(-cfg.silence_db / 20.0)).max(1e-5);
    let mut diff = vec![0.0f64; tau_max + 1];
    (0..n_frames)
        .map(|k| {
            if rms[k] < floor {
                return None;
            }
            let frame = &samples[k * hop..k * hop + frame_len];
            difference(frame, window, &mut diff);
            cumulative_mean_normalise(&mut diff);
            pick_period(&diff, tau_min, tau_max, cfg.threshold).map(|tau| sr / tau)
        })
        .collect()
}

/// d(τ) = Σ_{j<W} (x_j − x_{j+τ})², τ = 0..=τ_max.
fn difference(frame: &[f32], window: usize, out: &mut [f64]) {
    for (tau, d) in out.iter_mut().enumerate() {
        *d = (0..window)
            .map(|j| {
                let e = frame[j] as f64 - frame[j + tau] as f64;
                e * e
            })
            .sum();
    }
}

/// d'(0) = 1, d'(τ) = d(τ) · τ / Σ_{j=1..τ} d(j).
fn cumulative_mean_normalise(d: &mut [f64]) {
    let mut running = 0.0;
    d[0] = 1.0;
    for (tau, v) in d.iter_mut().enumerate().skip(1) {
        running += *v;
        *v = if running > 0.0 {
            *v * tau as f64 / running
        } else {
            1.0
        };
    }
}

/// First τ below the threshold, moved on to the bottom of its dip, refined by a parabola.
fn pick_period(d: &[f64], tau_min: usize, tau_max: usize, threshold: f64) -> Option<f64> {
    let mut tau = (tau_min..tau_max).find(|&t| d[t] < threshold)?;
    while tau + 1 < tau_max && d[tau + 1] < d[tau] {
        tau += 1;
    }
    let (a, b, c) = (d[tau - 1], d[tau], d[tau + 1]);
    let denom = a - 2.0 * b + c;
    let shift = if denom.abs() > 1e-12 {
        (0.5 * (a - c) / denom).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    Some(tau as f64 + shift)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn harmonic(f0: f64, sr: u32, seconds: f64) -> Vec<f32> {
        (0..(sr as f64 * seconds) as usize)
            .map(|i| {
                let t = i as f64 / sr as f64;
                (1..=5)
                    .map(|h| (2.0 * std::f64::consts::PI * f0 * h as f64 * t).sin() / h as f64)
                    .sum::<f64>() as f32
                    * 0.3
            })
            .collect()
    }

    #[test]
    fn tracks_harmonic_tones() {
        for f0 in [80.0, 150.0, 220.0, 400.0] {
            let track = yin_track(&harmonic(f0, 16_000, 0.5), 16_000, &YinConfig::default());
            assert!(!track.is_empty());
            for est in &track {
                let est = est.expect("a steady tone is voiced");
                assert!((est - f0).abs() / f0 < 0.01, "{f0}: {est}");
            }
        }
    }

    #[test]
    fn silence_and_noise_are_unvoiced() {
        let silence = vec![0.0f32; 8000];
        assert!(yin_track(&silence, 16_000, &YinConfig::default())
            .iter()
            .all(Option::is_none));
        let mut state = 12345u32;
        let noise: Vec<f32> = (0..8000)
            .map(|_| {
                state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
            })
            .collect();
        let track = yin_track(&noise, 16_000, &YinConfig::default());
        let voiced = track.iter().filter(|f| f.is_some()).count();
        assert!(voiced * 10 < track.len(), "{voiced} of {}", track.len());
    }
}
