//! The Whisper log-mel front end, as transformers' `WhisperFeatureExtractor` computes it (torch path,
//! `_torch_extract_fbank_features`) with the settings of the checkpoint's processor config.
//!
//! The reference pads every clip to `chunk_length` seconds (300 s for Qwen2.5-Omni: 30 000 frames)
//! and takes the log-mel of the whole padded buffer, but only the global maximum of that spectrogram
//! reaches the valid frames (through the `max − 8` floor). Here only the frames that see signal are
//! computed — the frames up to the clip end plus those whose window still reaches back into it, and,
//! for a clip that fills the buffer, those that the end reflection folds back onto it — and every
//! other frame, which holds nothing but `padding_value`, is represented by one computed padding frame.
//! The result is identical to computing all frames.

mod config;
mod filters;

use std::ops::Range;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use realfft::{RealFftPlanner, RealToComplex};

pub use config::FeatureExtractorConfig;
use filters::{hann_window, slaney_mel_filters, MelFilter};

/// The log clamp of `_torch_extract_fbank_features`.
const LOG_CLAMP: f64 = 1e-10;

#[derive(Debug, thiserror::Error)]
pub enum MelError {
    #[error("{origin}: feature_extractor.{field}: {message}")]
    Config {
        origin: String,
        field: &'static str,
        message: String,
    },
    #[error("{origin}: invalid feature_extractor section: {source}")]
    Json {
        origin: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("no audio samples to extract features from")]
    Empty,
    #[error(transparent)]
    Resample(#[from] super::resample::ResampleError),
    #[error("building the features tensor: {0}")]
    Tensor(#[from] candle_core::Error),
}

/// Log-mel features of one clip: only the valid frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    pub n_mels: usize,
    pub n_frames: usize,
    /// `[n_mels, n_frames]`, row-major.
    pub data: Vec<f32>,
    /// Maximum of the raw log10 spectrogram over the whole padded window (the floor is this − 8).
    pub log_max: f32,
    /// Length of the padded window in frames (the attention mask's length).
    pub padded_frames: usize,
}

impl Features {
    /// `[n_mels, n_frames]` f32.
    pub fn to_tensor(&self, device: &Device) -> candle_core::Result<Tensor> {
        Tensor::from_slice(&self.data, (self.n_mels, self.n_frames), device)
    }

    /// The `feature_attention_mask`: 1 for the valid frames, 0 for the padding.
    pub fn attention_mask(&self) -> Vec<i64> {
        let mut mask = vec![0i64; self.padded_frames];
        mask[..self.n_frames].fill(1);
        mask
    }
}

/// A clip seen as the reference's STFT input: truncated/padded to `n_samples`, then reflect-padded
/// by `n_fft / 2` on both sides (torch.stft's `center=True`).
#[derive(Debug, Clone, Copy)]
pub struct PaddedSignal<'a> {
    samples: &'a [f32],
    buffer_len: usize,
    padding_value: f32,
    centre_pad: usize,
}

impl<'a> PaddedSignal<'a> {
    pub fn new(samples: &'a [f32], cfg: &FeatureExtractorConfig) -> Self {
        let buffer_len = cfg.n_samples();
        Self {
            samples: &samples[..samples.len().min(buffer_len)],
            buffer_len,
            padding_value: cfg.padding_value,
            centre_pad: cfg.n_fft / 2,
        }
    }

    /// Sample `i` of the centre-padded buffer (`i` counts from the start of the reflect padding).
    fn get(&self, i: usize) -> f32 {
        let i = i as isize - self.centre_pad as isize;
        let last = self.buffer_len as isize - 1;
        let j = if i < 0 {
            -i
        } else if i > last {
            2 * last - i
        } else {
            i
        } as usize;
        self.samples.get(j).copied().unwrap_or(self.padding_value)
    }
}

/// The front end: window, FFT plan and mel filter bank for one config.
#[derive(Clone)]
pub struct LogMelSpectrogram {
    cfg: FeatureExtractorConfig,
    window: Vec<f64>,
    filters: Vec<MelFilter>,
    fft: Arc<dyn RealToComplex<f64>>,
}

impl LogMelSpectrogram {
    pub fn new(cfg: FeatureExtractorConfig) -> Self {
        let fft = RealFftPlanner::<f64>::new().plan_fft_forward(cfg.n_fft);
        let window = hann_window(cfg.n_fft);
        let filters = slaney_mel_filters(cfg.n_fft / 2 + 1, cfg.feature_size, cfg.sampling_rate);
        Self {
            cfg,
            window,
            filters,
            fft,
        }
    }

    pub fn config(&self) -> &FeatureExtractorConfig {
        &self.cfg
    }

    /// The whole front end for a decoded clip: resampling to `config().sampling_rate` (as
    /// `librosa.load(path, sr=16000)`), then [`Self::features`].
    pub fn clip_features(&self, clip: &super::wav::AudioClip) -> Result<Features, MelError> {
        let samples =
            super::resample::resample(&clip.samples, clip.sample_rate_hz, self.cfg.sampling_rate)?;
        self.features(&samples)
    }

    /// The features of a mono clip at `config().sampling_rate`.
    pub fn features(&self, samples: &[f32]) -> Result<Features, MelError> {
        let mut raw = Vec::new();
        let log_max = self.complete_raw(samples, &mut raw)?;
        let n_frames = self.cfg.valid_frames(samples.len());
        Ok(self.finalize(&raw[..n_frames * self.cfg.feature_size], log_max))
    }

    /// Extends `raw` — the frame-major raw log-mel of the clip's first `raw.len() / n_mels` frames,
    /// as a stream computed them — to every leading frame that sees the clip, and returns the maximum
    /// over the whole padded window (frames folded back by the end reflection and the padding frames
    /// included). `raw` must not hold more frames than the clip's valid ones.
    pub fn complete_raw(&self, samples: &[f32], raw: &mut Vec<f32>) -> Result<f32, MelError> {
        if samples.is_empty() {
            return Err(MelError::Empty);
        }
        let signal = PaddedSignal::new(samples, &self.cfg);
        let n_mels = self.cfg.feature_size;
        let total = self.cfg.nb_max_frames();
        let (head, tail) = self.signal_frames(signal.samples.len());
        let done = raw.len() / n_mels;
        assert!(
            raw.len().is_multiple_of(n_mels) && done <= head.end,
            "raw holds whole frames, and only frames that see the clip"
        );
        self.raw_frames(&signal, done..head.end, raw);
        let mut log_max = max_of(raw);
        if tail.start < total {
            let mut folded = Vec::new();
            self.raw_frames(&signal, tail.start..total, &mut folded);
            log_max = log_max.max(max_of(&folded));
        }
        if head.end < tail.start {
            log_max = log_max.max(max_of(&self.padding_frame()));
        }
        Ok(log_max)
    }

    /// Leading frames that `received` samples determine completely (a frame reaches `n_fft / 2`
    /// samples past its centre): what a stream can compute before the clip ends.
    pub fn final_frames(&self, received: usize) -> usize {
        let reach = self.cfg.n_fft - self.cfg.n_fft / 2;
        let received = received.min(self.cfg.n_samples());
        match received.checked_sub(reach) {
            Some(r) => (r / self.cfg.hop_length + 1).min(self.cfg.nb_max_frames()),
            None => 0,
        }
    }

    /// For a clip of `n` samples: the leading frames that see signal (`0..head`) and the start of the
    /// trailing frames that the end reflection folds back onto it (`tail..`); frames in between hold
    /// only padding.
    fn signal_frames(&self, n: usize) -> (Range<usize>, Range<usize>) {
        let (hop, pad, n_fft) = (self.cfg.hop_length, self.cfg.n_fft / 2, self.cfg.n_fft);
        let total = self.cfg.nb_max_frames();
        let head = (n + pad).div_ceil(hop).min(total);
        // Frame t's last buffer index t·hop − pad + n_fft − 1 reflects to 2(L−1) − that; it sees
        // signal once that is below n.
        let fold = 2 * (self.cfg.n_samples() - 1) + pad + 1;
        let tail = match fold.checked_sub(n + n_fft) {
            Some(d) => (d / hop + 1).max(head),
            None => head,
        }
        .min(total);
        (0..head, tail..total)
    }

    /// Raw `log10(max(mel, 1e-10))` of `frames`, appended frame-major (`n_mels` values per frame).
    pub fn raw_frames(&self, signal: &PaddedSignal, frames: Range<usize>, out: &mut Vec<f32>) {
        let n_fft = self.cfg.n_fft;
        let mut input = self.fft.make_input_vec();
        let mut spectrum = self.fft.make_output_vec();
        let mut scratch = self.fft.make_scratch_vec();
        let mut power = vec![0.0f64; n_fft / 2 + 1];
        out.reserve(frames.len() * self.filters.len());
        for t in frames {
            let start = t * self.cfg.hop_length;
            for (q, (x, w)) in input.iter_mut().zip(&self.window).enumerate() {
                *x = signal.get(start + q) as f64 * w;
            }
            self.fft
                .process_with_scratch(&mut input, &mut spectrum, &mut scratch)
                .expect("FFT buffers come from the plan that processes them");
            for (p, c) in power.iter_mut().zip(&spectrum) {
                *p = c.norm_sqr();
            }
            out.extend(self.filters.iter().map(|f| {
                let mel: f64 = f
                    .weights
                    .iter()
                    .zip(&power[f.start..])
                    .map(|(w, p)| w * p)
                    .sum();
                mel.max(LOG_CLAMP).log10() as f32
            }));
        }
    }

    /// Raw log-mel of a frame that holds only `padding_value` (all frames past the clip's reach).
    pub fn padding_frame(&self) -> Vec<f32> {
        let padding = [];
        let signal = PaddedSignal {
            samples: &padding,
            buffer_len: self.cfg.n_samples(),
            padding_value: self.cfg.padding_value,
            centre_pad: self.cfg.n_fft / 2,
        };
        let mut out = Vec::new();
        self.raw_frames(&signal, 0..1, &mut out);
        out
    }

    /// Applies the floor at `log_max − 8` and the `(x + 4) / 4` scaling in f32, as the reference, and
    /// transposes frame-major raw values to `[n_mels, frames]`.
    pub fn finalize(&self, raw: &[f32], log_max: f32) -> Features {
        let n_mels = self.cfg.feature_size;
        let n_frames = raw.len() / n_mels;
        let floor = log_max - 8.0;
        let mut data = vec![0.0f32; n_mels * n_frames];
        for (t, frame) in raw.chunks_exact(n_mels).enumerate() {
            for (m, v) in frame.iter().enumerate() {
                data[m * n_frames + t] = (v.max(floor) + 4.0) / 4.0;
            }
        }
        Features {
            n_mels,
            n_frames,
            data,
            log_max,
            padded_frames: self.cfg.nb_max_frames(),
        }
    }
}

pub fn max_of(values: &[f32]) -> f32 {
    values.iter().copied().fold(f32::NEG_INFINITY, f32::max)
}

#[cfg(test)]
mod tests;
