//! Tempo from an onset-strength envelope, after librosa's `onset_strength` and `feature.tempo`:
//! spectral flux of the log-compressed magnitude spectrogram (half-wave rectified, averaged over bins),
//! then the autocorrelation of the envelope weighted by a log-normal prior on BPM centred at 120 BPM
//! (librosa's `start_bpm = 120`, `std_bpm = 1` octave), peak refined by a parabola.
//!
//! Suited to music and other steady pulses. The arousal's tempo of speech is the syllable rate
//! ([`super::speech_rate`]) instead: on a few seconds of speech this estimator jumps between octaves
//! (docs/arousal.md, measured with `examples/arousal_study.rs`).

use super::stft::{Framing, Spectrogram};

/// Tempo-estimator settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TempoConfig {
    pub min_bpm: f64,
    pub max_bpm: f64,
    pub prior_bpm: f64,
    /// Width of the log-normal prior, in octaves.
    pub prior_octaves: f64,
    /// Seconds between onset-envelope frames.
    pub hop_s: f64,
}

impl Default for TempoConfig {
    fn default() -> Self {
        Self {
            min_bpm: 30.0,
            max_bpm: 300.0,
            prior_bpm: 120.0,
            prior_octaves: 1.0,
            hop_s: 0.01,
        }
    }
}

/// Onset strength per frame (one value per frame after the first) and the frame period in seconds.
pub fn onset_envelope(samples: &[f32], sample_rate_hz: u32, hop_s: f64) -> (Vec<f64>, f64) {
    let n_fft = Framing::for_rate(sample_rate_hz).n_fft;
    let hop = ((sample_rate_hz as f64 * hop_s).round() as usize).max(1);
    let spec = Spectrogram::new(samples, sample_rate_hz, Framing { n_fft, hop });
    let log: Vec<Vec<f64>> = spec
        .frames
        .iter()
        .map(|f| f.iter().map(|&m| (1.0 + 1000.0 * m as f64).ln()).collect())
        .collect();
    let envelope = log
        .windows(2)
        .map(|w| {
            let rise: f64 = w[1].iter().zip(&w[0]).map(|(b, a)| (b - a).max(0.0)).sum();
            rise / w[1].len() as f64
        })
        .collect();
    (envelope, spec.hop_s())
}

/// Global tempo in BPM, or `None` when the clip is too short or has no onsets.
pub fn estimate_tempo(samples: &[f32], sample_rate_hz: u32, cfg: &TempoConfig) -> Option<f64> {
    let (envelope, period_s) = onset_envelope(samples, sample_rate_hz, cfg.hop_s);
    tempo_from_envelope(&envelope, period_s, cfg)
}

pub fn tempo_from_envelope(envelope: &[f64], period_s: f64, cfg: &TempoConfig) -> Option<f64> {
    let lag_min = ((60.0 / cfg.max_bpm / period_s).floor() as usize).max(1);
    let lag_max = (60.0 / cfg.min_bpm / period_s).ceil() as usize;
    if envelope.len() < 2 * lag_min + 2 {
        return None;
    }
    let lag_max = lag_max.min(envelope.len() - 2);
    let mean = envelope.iter().sum::<f64>() / envelope.len() as f64;
    let centred: Vec<f64> = envelope.iter().map(|v| v - mean).collect();
    let energy: f64 = centred.iter().map(|v| v * v).sum();
    if energy <= 1e-12 {
        return None;
    }
    // Unbiased autocorrelation (divided by the overlap), so long lags are not penalised twice.
    let ac = |lag: usize| -> f64 {
        let n = centred.len() - lag;
        centred[..n]
            .iter()
            .zip(&centred[lag..])
            .map(|(a, b)| a * b)
            .sum::<f64>()
            / n as f64
    };
    let prior = |lag: f64| -> f64 {
        let bpm = 60.0 / (lag * period_s);
        (-0.5 * ((bpm / cfg.prior_bpm).log2() / cfg.prior_octaves).powi(2)).exp()
    };
    let scores: Vec<f64> = (lag_min - 1..=lag_max + 1)
        .map(|lag| ac(lag) * prior(lag as f64))
        .collect();
    // scores[i] belongs to lag_min - 1 + i; search lag_min..=lag_max.
    let best = (1..scores.len() - 1).max_by(|&a, &b| scores[a].total_cmp(&scores[b]))?;
    if scores[best] <= 0.0 {
        return None;
    }
    let (a, b, c) = (scores[best - 1], scores[best], scores[best + 1]);
    let denom = a - 2.0 * b + c;
    let shift = if denom.abs() > 1e-15 {
        (0.5 * (a - c) / denom).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    let lag = (lag_min - 1 + best) as f64 + shift;
    Some(60.0 / (lag * period_s))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 10 ms clicks of a decaying 1 kHz burst at `bpm`.
    pub(crate) fn click_track(bpm: f64, sr: u32, seconds: f64) -> Vec<f32> {
        let n = (sr as f64 * seconds) as usize;
        let period = 60.0 / bpm * sr as f64;
        let click = (0.01 * sr as f64) as usize;
        let mut x = vec![0.0f32; n];
        let mut k = 0.0;
        while (k as usize) < n {
            let start = k as usize;
            for j in 0..click.min(n - start) {
                let t = j as f64 / sr as f64;
                x[start + j] = ((2.0 * std::f64::consts::PI * 1000.0 * t).sin()
                    * (-(j as f64) / (click as f64 / 4.0)).exp())
                    as f32
                    * 0.8;
            }
            k += period;
        }
        x
    }

    #[test]
    fn click_tracks() {
        for bpm in [90.0, 120.0, 150.0] {
            let est = estimate_tempo(
                &click_track(bpm, 16_000, 12.0),
                16_000,
                &TempoConfig::default(),
            )
            .expect("a click track has a tempo");
            assert!((est - bpm).abs() / bpm < 0.03, "{bpm}: {est}");
        }
    }

    #[test]
    fn silence_has_no_tempo() {
        assert_eq!(
            estimate_tempo(&vec![0.0; 32_000], 16_000, &TempoConfig::default()),
            None
        );
        assert_eq!(
            estimate_tempo(&[0.1; 10], 16_000, &TempoConfig::default()),
            None
        );
    }
}
