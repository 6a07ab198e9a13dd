//! The paper's acoustic arousal ("Multimodal CoT"):
//!
//! A = 0.4·σ(R_n; 8, 0.4) + 0.4·σ(F_n; 10, 0.5) + 0.15·σ(T_n; 7, 0.5) + 0.05·σ(C_n; 6, 0.4),
//! clipped to [0, 1], with σ(x; k, x0) = 1 / (1 + e^(−k(x − x0))).
//!
//! The paper does not say how R, F, T and C are normalised. Here each is min-max normalised over a
//! named range ([`ArousalRanges`], overridable): x_n = (x − lo) / (hi − lo), *not* clipped, because
//! the sigmoid already bounds the term and clipping would make every value beyond a range look alike.
//! Features (all over the whole clip):
//! - R: mean frame RMS (32 ms frames, silence included, as librosa's `feature.rms(...).mean()`);
//! - F: mean YIN F0 over voiced frames ([`super::pitch`]); a clip with no voiced frame has F = lo;
//! - T: the speaking rate as beats per minute, one beat per two syllable nuclei
//!   ([`super::speech_rate`]); no nucleus found: T = lo. A beat tracker on the onset envelope
//!   ([`super::onset`]) jumps between octaves on a few seconds of speech and barely follows a time
//!   stretch; the syllable rate does (docs/arousal.md has both measured on stretched speech);
//! - C: mean magnitude-weighted spectral centroid over non-silent frames.

use serde::{Deserialize, Serialize};

use super::pitch::{yin_track, YinConfig};
use super::speech_rate::{speech_rate, SpeechRateConfig};
use super::stft::{frame_rms, Framing, Spectrogram};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ArousalError {
    #[error("{origin}: the audio is empty")]
    Empty { origin: String },
    #[error("{origin}: sample {index} is not a finite number")]
    NotFinite { origin: String, index: usize },
    #[error("{origin}: sample rate {rate_hz} Hz is too low for pitch analysis (at least 4000 Hz)")]
    SampleRate { origin: String, rate_hz: u32 },
    #[error("arousal range {name}: [{lo}, {hi}] is not an increasing pair of finite numbers")]
    Range {
        name: &'static str,
        lo: f64,
        hi: f64,
    },
}

/// A normalisation range `[lo, hi]` for one feature.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FeatureRange {
    pub lo: f64,
    pub hi: f64,
}

impl FeatureRange {
    pub const fn new(lo: f64, hi: f64) -> Self {
        Self { lo, hi }
    }

    pub fn normalise(&self, x: f64) -> f64 {
        (x - self.lo) / (self.hi - self.lo)
    }
}

/// The normalisation ranges. Defaults are chosen for speech:
/// - `rms`: 0 … 0.2 full scale (speech at −20 dBFS RMS sits at 0.5, the sigmoid's steep part);
/// - `f0_hz`: 60 … 400 Hz (low male to high female/child voices);
/// - `tempo_bpm`: 60 … 200 BPM (120–400 syllables a minute: slow to fast speech);
/// - `centroid_hz`: 0 … 4000 Hz (the band where speech energy lies).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ArousalRanges {
    pub rms: FeatureRange,
    pub f0_hz: FeatureRange,
    pub tempo_bpm: FeatureRange,
    pub centroid_hz: FeatureRange,
}

impl Default for ArousalRanges {
    fn default() -> Self {
        Self {
            rms: FeatureRange::new(0.0, 0.2),
            f0_hz: FeatureRange::new(60.0, 400.0),
            tempo_bpm: FeatureRange::new(60.0, 200.0),
            centroid_hz: FeatureRange::new(0.0, 4000.0),
        }
    }
}

impl ArousalRanges {
    pub fn validate(&self) -> Result<(), ArousalError> {
        for (name, r) in [
            ("rms", self.rms),
            ("f0_hz", self.f0_hz),
            ("tempo_bpm", self.tempo_bpm),
            ("centroid_hz", self.centroid_hz),
        ] {
            if !(r.lo.is_finite() && r.hi.is_finite() && r.hi > r.lo) {
                return Err(ArousalError::Range {
                    name,
                    lo: r.lo,
                    hi: r.hi,
                });
            }
        }
        Ok(())
    }
}

/// The normalised features R_n, F_n, T_n, C_n.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NormalisedFeatures {
    pub rms: f64,
    pub f0: f64,
    pub tempo: f64,
    pub centroid: f64,
}

/// Arousal and the features it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArousalReport {
    pub arousal: f64,
    pub rms_energy: f64,
    /// Mean F0 of voiced frames; 0 when no frame is voiced.
    pub f0_hz: f64,
    pub voiced_fraction: f64,
    /// Speaking rate in beats per minute (one beat per two syllable nuclei, see
    /// [`super::speech_rate`]); 0 when no nucleus was found.
    pub tempo_bpm: f64,
    pub spectral_centroid_hz: f64,
    pub normalised: NormalisedFeatures,
    pub ranges: ArousalRanges,
    pub duration_s: f64,
}

/// σ(x; k, x0) of the paper.
pub fn sigmoid(x: f64, k: f64, x0: f64) -> f64 {
    1.0 / (1.0 + (-k * (x - x0)).exp())
}

/// The paper's weighted sum, clipped to [0, 1].
pub fn arousal_from_features(n: &NormalisedFeatures) -> f64 {
    let a = 0.4 * sigmoid(n.rms, 8.0, 0.4)
        + 0.4 * sigmoid(n.f0, 10.0, 0.5)
        + 0.15 * sigmoid(n.tempo, 7.0, 0.5)
        + 0.05 * sigmoid(n.centroid, 6.0, 0.4);
    a.clamp(0.0, 1.0)
}

/// Computes the acoustic arousal of a mono clip; `origin` names it in errors.
pub fn acoustic_arousal(
    samples: &[f32],
    sample_rate_hz: u32,
    ranges: &ArousalRanges,
    origin: &str,
) -> Result<ArousalReport, ArousalError> {
    ranges.validate()?;
    if samples.is_empty() {
        return Err(ArousalError::Empty {
            origin: origin.into(),
        });
    }
    if let Some(index) = samples.iter().position(|s| !s.is_finite()) {
        return Err(ArousalError::NotFinite {
            origin: origin.into(),
            index,
        });
    }
    if sample_rate_hz < 4000 {
        return Err(ArousalError::SampleRate {
            origin: origin.into(),
            rate_hz: sample_rate_hz,
        });
    }
    let framing = Framing::for_rate(sample_rate_hz);
    let rms = frame_rms(samples, framing);
    let rms_energy = rms.iter().sum::<f64>() / rms.len() as f64;

    let track = yin_track(samples, sample_rate_hz, &YinConfig::default());
    let voiced: Vec<f64> = track.iter().flatten().copied().collect();
    let f0_hz = mean(&voiced).unwrap_or(0.0);
    let voiced_fraction = if track.is_empty() {
        0.0
    } else {
        voiced.len() as f64 / track.len() as f64
    };

    let tempo_bpm = speech_rate(samples, sample_rate_hz, &SpeechRateConfig::default())
        .tempo_bpm()
        .unwrap_or(0.0);
    let spectral_centroid_hz = mean_centroid(samples, sample_rate_hz, framing, &rms);

    let or_lo = |x: f64, r: FeatureRange| if x > 0.0 { x } else { r.lo };
    let normalised = NormalisedFeatures {
        rms: ranges.rms.normalise(rms_energy),
        f0: ranges.f0_hz.normalise(or_lo(f0_hz, ranges.f0_hz)),
        tempo: ranges
            .tempo_bpm
            .normalise(or_lo(tempo_bpm, ranges.tempo_bpm)),
        centroid: ranges.centroid_hz.normalise(spectral_centroid_hz),
    };
    Ok(ArousalReport {
        arousal: arousal_from_features(&normalised),
        rms_energy,
        f0_hz,
        voiced_fraction,
        tempo_bpm,
        spectral_centroid_hz,
        normalised,
        ranges: *ranges,
        duration_s: samples.len() as f64 / sample_rate_hz as f64,
    })
}

/// Mean over frames within 60 dB of the loudest of Σ f·|X(f)| / Σ |X(f)|.
fn mean_centroid(samples: &[f32], sample_rate_hz: u32, framing: Framing, rms: &[f64]) -> f64 {
    let spec = Spectrogram::new(samples, sample_rate_hz, framing);
    let loudest = rms.iter().cloned().fold(0.0, f64::max);
    let floor = loudest * 1e-3;
    let centroids: Vec<f64> = spec
        .frames
        .iter()
        .zip(rms)
        .filter(|(_, &r)| r > floor && r > 0.0)
        .filter_map(|(frame, _)| {
            let total: f64 = frame.iter().map(|&m| m as f64).sum();
            (total > 0.0).then(|| {
                frame
                    .iter()
                    .enumerate()
                    .map(|(k, &m)| spec.bin_hz(k) * m as f64)
                    .sum::<f64>()
                    / total
            })
        })
        .collect();
    mean(&centroids).unwrap_or(0.0)
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_and_clip() {
        let at = |x: f64| NormalisedFeatures {
            rms: x,
            f0: x,
            tempo: x,
            centroid: x,
        };
        assert!(arousal_from_features(&at(1e6)) <= 1.0);
        assert!((arousal_from_features(&at(1e6)) - 1.0).abs() < 1e-12);
        assert!(arousal_from_features(&at(-1e6)).abs() < 1e-12);
        // At each midpoint a term is half its weight.
        let mid = NormalisedFeatures {
            rms: 0.4,
            f0: 0.5,
            tempo: 0.5,
            centroid: 0.4,
        };
        assert!((arousal_from_features(&mid) - 0.5).abs() < 1e-12);
        assert!((sigmoid(0.5, 10.0, 0.4) - 1.0 / (1.0 + (-1.0f64).exp())).abs() < 1e-15);
    }

    #[test]
    fn bad_input_is_an_error() {
        let r = ArousalRanges::default();
        assert!(matches!(
            acoustic_arousal(&[], 16_000, &r, "x.wav"),
            Err(ArousalError::Empty { .. })
        ));
        assert!(matches!(
            acoustic_arousal(&[0.0, f32::NAN], 16_000, &r, "x.wav"),
            Err(ArousalError::NotFinite { index: 1, .. })
        ));
        let bad = ArousalRanges {
            f0_hz: FeatureRange::new(400.0, 60.0),
            ..r
        };
        assert!(matches!(
            acoustic_arousal(&[0.0; 100], 16_000, &bad, "x.wav"),
            Err(ArousalError::Range { name: "f0_hz", .. })
        ));
    }

    #[test]
    fn silence_is_low_arousal() {
        let report = acoustic_arousal(&vec![0.0; 16_000], 16_000, &ArousalRanges::default(), "s")
            .expect("silence is valid audio");
        assert_eq!(report.f0_hz, 0.0);
        assert_eq!(report.voiced_fraction, 0.0);
        assert!(report.arousal < 0.1, "{}", report.arousal);
    }
}
