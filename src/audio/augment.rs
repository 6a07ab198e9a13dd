//! Emotional variants of a spoken command (the paper's data synthesis): the same words, with tempo,
//! pitch and energy changed independently ([`super::stretch`]: WSOLA + band-limited resampling, not a
//! plain resample that would change tempo and pitch together).
//!
//! Defaults (documented in `echovla augment --help`):
//! - urgent: 1.25× tempo, +3 semitones, +4 dB;
//! - hesitant: 0.8× tempo, −2 semitones, −5 dB.
//!
//! With a seed, each change is jittered uniformly by up to ±`jitter` of its size (tempo and pitch in
//! log scale), for varied training data. If the gain would clip, the whole clip is scaled to a peak of
//! 0.99 instead and the report says which gain was applied.

use rand::rngs::StdRng;
use rand::Rng;
use serde::Serialize;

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

/// The variant and what was applied.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Variant {
    #[serde(skip)]
    pub samples: Vec<f32>,
    pub params: VariantParams,
    /// The gain actually applied (lower than asked when the asked gain would clip).
    pub applied_gain_db: f64,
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
    let peak = out.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
    let mut gain = 10f64.powf(params.gain_db / 20.0);
    if peak * gain > 0.99 && peak > 0.0 {
        gain = 0.99 / peak;
    }
    out.iter_mut().for_each(|v| *v = (*v as f64 * gain) as f32);
    Ok(Variant {
        samples: out,
        params,
        applied_gain_db: 20.0 * gain.log10(),
    })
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

    #[test]
    fn gain_is_limited_to_avoid_clipping() {
        let x: Vec<f32> = (0..8000).map(|i| 0.9 * (i as f32 * 0.05).sin()).collect();
        let v = make_variant(
            &x,
            16_000,
            VariantParams {
                tempo: 1.0,
                semitones: 0.0,
                gain_db: 6.0,
            },
        )
        .expect("valid input");
        assert!(v.samples.iter().all(|s| s.abs() <= 0.99 + 1e-6));
        assert!(v.applied_gain_db < 6.0);
        let bad = VariantParams {
            tempo: 0.0,
            semitones: 0.0,
            gain_db: 0.0,
        };
        assert!(matches!(
            make_variant(&x, 16_000, bad),
            Err(AugmentError::Parameter { name: "tempo", .. })
        ));
    }
}
