//! Emotional variants of a spoken command (the paper's data synthesis): the same words, with tempo,
//! pitch and energy changed independently ([`super::stretch`]: WSOLA + band-limited resampling, not a
//! plain resample that would change tempo and pitch together).
//!
//! Defaults (documented in `echovla augment --help`):
//! - urgent: 1.25× tempo, +3 semitones, +4 dB;
//! - hesitant: 0.8× tempo, −2 semitones, −5 dB.
//!
//! With a seed, each change is jittered uniformly by up to ±`jitter` of its size (tempo and pitch in
//! log scale), for varied training data.
//!
//! The energy change is kept where it can be: the full gain is applied and the peaks it pushes over
//! 0.99 are taken down by a look-ahead limiter ([`super::limiter`]), so the loudness of the speech
//! between the peaks changes by the requested amount. (Scaling the whole clip to a 0.99 peak
//! instead, as before, turned "+4 dB" into +1.7 dB on espeak-ng speech.) Only where the limiter
//! would have to take more than [`MAX_LIMITING_DB`] off the loudest peak is the gain itself lowered.
//! [`Variant`] reports the gain applied, the limiting and the resulting RMS change.

use rand::rngs::StdRng;
use rand::Rng;
use serde::Serialize;

use super::limiter::{limit, LimiterConfig};
use super::stretch::{change_tempo_and_pitch, WsolaConfig};
use crate::plan::Emotion;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AugmentError {
    #[error("the {0} emotion has no variant (choose urgent or hesitant)")]
    Emotion(Emotion),
    #[error("{name} must be a positive finite number, got {value}")]
    Parameter { name: &'static str, value: f64 },
    #[error("the audio is empty")]
    Empty,
}

/// One variant's changes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct VariantParams {
    /// Speed of speech, > 1 faster.
    pub tempo: f64,
    pub semitones: f64,
    pub gain_db: f64,
}

impl VariantParams {
    pub fn for_emotion(emotion: Emotion) -> Result<Self, AugmentError> {
        match emotion {
            Emotion::Urgent => Ok(Self {
                tempo: 1.25,
                semitones: 3.0,
                gain_db: 4.0,
            }),
            Emotion::Hesitant => Ok(Self {
                tempo: 0.8,
                semitones: -2.0,
                gain_db: -5.0,
            }),
            Emotion::Normal => Err(AugmentError::Emotion(Emotion::Normal)),
        }
    }

    /// Scales each change by a factor drawn uniformly from [1 − jitter, 1 + jitter].
    pub fn jittered(self, rng: &mut StdRng, jitter: f64) -> Self {
        let mut scale = || 1.0 + jitter * (2.0 * rng.random::<f64>() - 1.0);
        Self {
            tempo: self.tempo.powf(scale()),
            semitones: self.semitones * scale(),
            gain_db: self.gain_db * scale(),
        }
    }

    fn validate(&self) -> Result<(), AugmentError> {
        if !(self.tempo.is_finite() && self.tempo > 0.0) {
            return Err(AugmentError::Parameter {
                name: "tempo",
                value: self.tempo,
            });
        }
        for (name, value) in [("semitones", self.semitones), ("gain_db", self.gain_db)] {
            if !value.is_finite() {
                return Err(AugmentError::Parameter { name, value });
            }
        }
        Ok(())
    }
}

/// The most the limiter may take off the loudest peak, in dB. Speech has a crest factor of
/// 15–20 dB; a few dB off its loudest glottal pulses is inaudible, while limiting much deeper
/// flattens the vowels themselves.
pub const MAX_LIMITING_DB: f64 = 6.0;

/// The variant and what was applied.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Variant {
    #[serde(skip)]
    pub samples: Vec<f32>,
    /// The changes asked for.
    pub params: VariantParams,
    /// The gain applied before limiting: `params.gain_db` unless the limiter would have had to
    /// take more than [`MAX_LIMITING_DB`] off the loudest peak.
    pub applied_gain_db: f64,
    /// The deepest gain reduction of the limiter, in dB (0: nothing was limited).
    pub limiting_db: f64,
    /// Share of the samples the limiter turned down.
    pub limited_fraction: f64,
    /// RMS of the variant against the tempo- and pitch-changed clip before any gain, in dB: the
    /// energy change the variant really has.
    pub rms_change_db: f64,
}

pub fn make_variant(
    samples: &[f32],
    sample_rate_hz: u32,
    params: VariantParams,
) -> Result<Variant, AugmentError> {
    params.validate()?;
    if samples.is_empty() {
        return Err(AugmentError::Empty);
    }
    let pitch_ratio = 2f64.powf(params.semitones / 12.0);
    let mut out = change_tempo_and_pitch(
        samples,
        sample_rate_hz,
        params.tempo,
        pitch_ratio,
        &WsolaConfig::default(),
    );
    let before_gain = rms(&out);
    let peak = out.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
    let limiter = LimiterConfig::default();
    let mut gain = 10f64.powf(params.gain_db / 20.0);
    let most = limiter.ceiling as f64 * 10f64.powf(MAX_LIMITING_DB / 20.0);
    if peak * gain > most {
        gain = most / peak;
    }
    out.iter_mut().for_each(|v| *v = (*v as f64 * gain) as f32);
    let limited = limit(&mut out, sample_rate_hz, &limiter);
    let rms_change_db = if before_gain > 0.0 {
        20.0 * (rms(&out) / before_gain).log10()
    } else {
        0.0
    };
    Ok(Variant {
        samples: out,
        params,
        applied_gain_db: 20.0 * gain.log10(),
        limiting_db: limited.max_reduction_db,
        limited_fraction: limited.limited_fraction,
        rms_change_db,
    })
}

fn rms(x: &[f32]) -> f64 {
    if x.is_empty() {
        return 0.0;
    }
    (x.iter().map(|&v| (v as f64) * (v as f64)).sum::<f64>() / x.len() as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn defaults_and_jitter() {
        let u = VariantParams::for_emotion(Emotion::Urgent).expect("urgent has a variant");
        assert!(u.tempo > 1.0 && u.semitones > 0.0 && u.gain_db > 0.0);
        let h = VariantParams::for_emotion(Emotion::Hesitant).expect("hesitant has a variant");
        assert!(h.tempo < 1.0 && h.semitones < 0.0 && h.gain_db < 0.0);
        assert!(VariantParams::for_emotion(Emotion::Normal).is_err());
        let j = u.jittered(&mut StdRng::seed_from_u64(1), 0.1);
        assert!(j != u && j.tempo > 1.0 && (j.semitones - 3.0).abs() <= 0.3);
        assert_eq!(j, u.jittered(&mut StdRng::seed_from_u64(1), 0.1));
    }

    /// One second of a 200 Hz tone at `amplitude`, 2.5× louder for 10 ms every 0.5 s.
    fn peaky(amplitude: f32) -> Vec<f32> {
        (0..16_000)
            .map(|i| {
                let peak = if i % 8000 < 160 { 2.5 } else { 1.0 };
                amplitude * peak * (2.0 * std::f32::consts::PI * 200.0 * i as f32 / 16_000.0).sin()
            })
            .collect()
    }

    fn gain_only(gain_db: f64) -> VariantParams {
        VariantParams {
            tempo: 1.0,
            semitones: 0.0,
            gain_db,
        }
    }

    #[test]
    fn the_gain_is_kept_and_the_peaks_limited() {
        // Peaks at 0.95: +4 dB would take them to 1.5; the limiter takes 3.6 dB off them while the
        // rest of the clip gets the full 4 dB (scaling the clip to a 0.99 peak would give +0.36 dB).
        let x = peaky(0.38);
        let v = make_variant(&x, 16_000, gain_only(4.0)).expect("valid input");
        assert!(
            v.samples.iter().all(|s| s.abs() <= 0.99),
            "a peak got through"
        );
        assert!((v.applied_gain_db - 4.0).abs() < 1e-9, "{v:?}");
        assert!(v.limiting_db > 3.0 && v.limiting_db < 4.0, "{v:?}");
        assert!(v.rms_change_db > 3.0, "{v:?}");
        // Between the peaks, past the limiter's release, the full gain.
        let gain = rms(&v.samples[5000..7800]) / rms(&x[5000..7800]);
        assert!((20.0 * gain.log10() - 4.0).abs() < 0.05, "{gain}");
    }

    #[test]
    fn the_gain_is_lowered_only_past_the_limiting_cap() {
        let x = peaky(0.38);
        let v = make_variant(&x, 16_000, gain_only(12.0)).expect("valid input");
        assert!(
            v.samples.iter().all(|s| s.abs() <= 0.99),
            "a peak got through"
        );
        // 0.95 · g may reach 0.99 · 10^(6/20): g = +6.36 dB, and the limiter takes the 6 dB.
        assert!((v.applied_gain_db - 6.36).abs() < 0.01, "{v:?}");
        assert!((v.limiting_db - MAX_LIMITING_DB).abs() < 0.05, "{v:?}");
        // A cut needs no limiting and is exact.
        let v = make_variant(&x, 16_000, gain_only(-5.0)).expect("valid input");
        assert!((v.applied_gain_db + 5.0).abs() < 1e-9, "{v:?}");
        assert_eq!((v.limiting_db, v.limited_fraction), (0.0, 0.0));
        assert!((v.rms_change_db + 5.0).abs() < 1e-4, "{v:?}");
    }

    #[test]
    fn bad_parameters_are_errors() {
        let bad = VariantParams {
            tempo: 0.0,
            semitones: 0.0,
            gain_db: 0.0,
        };
        assert!(matches!(
            make_variant(&[0.1; 100], 16_000, bad),
            Err(AugmentError::Parameter { name: "tempo", .. })
        ));
        assert_eq!(
            make_variant(&[], 16_000, gain_only(1.0)),
            Err(AugmentError::Empty)
        );
    }
}
