//! `WhisperFeatureExtractor` settings as the checkpoint's processor config gives them.

use serde::Deserialize;
use serde_json::Value;

use super::MelError;

/// The feature extractor's settings (`preprocessor_config.json`). Missing fields take the defaults of
/// transformers' `WhisperFeatureExtractor.__init__`; a missing section takes Qwen2.5-Omni's released
/// values ([`FeatureExtractorConfig::omni`]).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct FeatureExtractorConfig {
    #[serde(default = "defaults::feature_size")]
    pub feature_size: usize,
    #[serde(default = "defaults::sampling_rate")]
    pub sampling_rate: u32,
    #[serde(default = "defaults::hop_length")]
    pub hop_length: usize,
    /// Seconds every clip is padded (or truncated) to.
    #[serde(default = "defaults::chunk_length")]
    pub chunk_length: usize,
    #[serde(default = "defaults::n_fft")]
    pub n_fft: usize,
    #[serde(default)]
    pub padding_value: f32,
    #[serde(default)]
    pub dither: f64,
}

mod defaults {
    pub fn feature_size() -> usize {
        80
    }
    pub fn sampling_rate() -> u32 {
        16_000
    }
    pub fn hop_length() -> usize {
        160
    }
    pub fn chunk_length() -> usize {
        30
    }
    pub fn n_fft() -> usize {
        400
    }
}

impl FeatureExtractorConfig {
    /// Qwen2.5-Omni's released `preprocessor_config.json`.
    pub fn omni() -> Self {
        Self {
            feature_size: 128,
            sampling_rate: 16_000,
            hop_length: 160,
            chunk_length: 300,
            n_fft: 400,
            padding_value: 0.0,
            dither: 0.0,
        }
    }

    /// Parses the `feature_extractor` section returned by `config::load_processor_sections`;
    /// `origin` names the model directory in errors.
    pub fn from_section(section: &Value, origin: &str) -> Result<Self, MelError> {
        if section.as_object().is_none_or(|o| o.is_empty()) {
            return Ok(Self::omni());
        }
        if let Some(kind) = section
            .get("feature_extractor_type")
            .and_then(Value::as_str)
        {
            if kind != "WhisperFeatureExtractor" {
                return Err(MelError::Config {
                    origin: origin.into(),
                    field: "feature_extractor_type",
                    message: format!(
                        "{kind:?} is not supported (expected WhisperFeatureExtractor)"
                    ),
                });
            }
        }
        let cfg: Self =
            serde_json::from_value(section.clone()).map_err(|source| MelError::Json {
                origin: origin.into(),
                source,
            })?;
        cfg.validate(origin)?;
        Ok(cfg)
    }

    fn validate(&self, origin: &str) -> Result<(), MelError> {
        let bad = |field, message: String| {
            Err(MelError::Config {
                origin: origin.into(),
                field,
                message,
            })
        };
        if self.feature_size == 0 {
            return bad("feature_size", "must be at least 1".into());
        }
        if self.n_fft < 2 {
            return bad("n_fft", format!("{} is too small", self.n_fft));
        }
        if self.hop_length == 0 {
            return bad("hop_length", "must be at least 1".into());
        }
        if self.sampling_rate == 0 {
            return bad("sampling_rate", "must be positive".into());
        }
        if self.n_samples() <= self.n_fft / 2 || self.nb_max_frames() == 0 {
            return bad(
                "chunk_length",
                format!(
                    "{} s is shorter than one analysis window",
                    self.chunk_length
                ),
            );
        }
        if self.dither != 0.0 {
            return bad(
                "dither",
                format!(
                    "{} is not supported (it makes features random)",
                    self.dither
                ),
            );
        }
        if !self.padding_value.is_finite() {
            return bad("padding_value", "must be finite".into());
        }
        Ok(())
    }

    /// Samples every clip is padded or truncated to.
    pub fn n_samples(&self) -> usize {
        self.chunk_length * self.sampling_rate as usize
    }

    /// Frames of the padded spectrogram (after the reference drops the last STFT frame).
    pub fn nb_max_frames(&self) -> usize {
        let pad = self.n_fft / 2;
        (self.n_samples() + 2 * pad).saturating_sub(self.n_fft) / self.hop_length
    }

    /// Frames of a clip of `n` samples that the attention mask marks valid: `ceil(n / hop)`.
    pub fn valid_frames(&self, n: usize) -> usize {
        n.min(self.n_samples())
            .div_ceil(self.hop_length)
            .min(self.nb_max_frames())
    }
}
