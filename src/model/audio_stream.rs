//! Chunk-wise audio encoding while the speech is still arriving.
//!
//! The audio tower is chunk-local (convs see zero padding at chunk edges, attention stays inside a
//! chunk, positions restart), so each `2·n_window`-frame chunk can be encoded as soon as its frames
//! are final: a frame needs `n_fft / 2` samples past its centre (the STFT's look-ahead). After the
//! last samples only the tail chunk remains, plus pooling and projection (row-local).
//!
//! One thing is not chunk-local: the log-mel floor at `max − 8`, where max is over the whole padded
//! window. A chunk encoded early uses the running maximum; if the clip later gets louder and the
//! chunk holds values below the final `max − 8`, its features differ from the whole-clip ones.
//! [`ClampPolicy::Exact`] re-encodes exactly those chunks at `finish` (the result then equals
//! whole-clip encoding); [`ClampPolicy::Running`] keeps them. [`StreamStats`] reports how often it
//! happened. Measured on the fixtures' 60 s of espeak speech (`tests/audio_stream.rs`): 31 % of the
//! feature values sit on the floor, so although the running maximum was never more than 0.004 log10
//! units below the final one, 11 of the 30 early chunks were stale; keeping them (Running) moves the
//! embeddings by rel L2 2.4e-4, re-encoding them (Exact) costs 11 chunk encodes at `finish`.

use std::sync::Arc;

use candle_core::Tensor;

use super::audio_encoder::{AudioEncoder, AudioEncoderError};
use crate::audio::mel::{max_of, Features, LogMelSpectrogram, MelError, PaddedSignal};
use crate::audio::resample::{ResampleError, StreamResampler};

#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    #[error(transparent)]
    Resample(#[from] ResampleError),
    #[error(transparent)]
    Mel(#[from] MelError),
    #[error(transparent)]
    Encoder(#[from] AudioEncoderError),
    #[error("building a chunk's features: {0}")]
    Tensor(#[from] candle_core::Error),
}

/// What to do with chunks encoded under a running maximum that turned out too low.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClampPolicy {
    /// Re-encode them at `finish`: the embeddings equal whole-clip encoding.
    Exact,
    /// Keep them: no extra work at the end, embeddings differ where the floor changed.
    Running,
}

/// Counts of one stream, for latency accounting and the clamp measurement.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StreamStats {
    /// Chunks encoded during `push` (before the clip ended).
    pub chunks_early: usize,
    /// Early chunks whose features the final maximum changed.
    pub chunks_stale: usize,
    /// Of those, re-encoded at `finish` (all of them under [`ClampPolicy::Exact`]).
    pub chunks_reencoded: usize,
    /// Chunks encoded at `finish`.
    pub chunks_at_finish: usize,
    /// Final log-mel maximum minus the running maximum each stale chunk was encoded with (largest).
    pub max_shortfall: f32,
}

/// The result of a finished stream.
#[derive(Debug, Clone)]
pub struct StreamOutput {
    /// `[output_len(F), output_dim]`.
    pub embeds: Tensor,
    /// The whole clip's features (identical to `LogMelSpectrogram::features` on the same samples).
    pub features: Features,
    pub stats: StreamStats,
    /// Indices of the early chunks the final maximum made stale (re-encoded under `Exact`).
    pub stale_chunks: Vec<usize>,
}

struct EncodedChunk {
    hidden: Tensor,
    log_max: f32,
    raw_min: f32,
}

/// Accepts samples at any rate, resamples them, and encodes every completed chunk once.
pub struct StreamingAudioEncoder {
    encoder: Arc<AudioEncoder>,
    mel: Arc<LogMelSpectrogram>,
    policy: ClampPolicy,
    resampler: StreamResampler,
    samples: Vec<f32>,
    /// Raw log-mel of the final frames so far, frame-major.
    raw: Vec<f32>,
    running_max: f32,
    chunks: Vec<EncodedChunk>,
}

impl StreamingAudioEncoder {
    pub fn new(
        encoder: Arc<AudioEncoder>,
        mel: Arc<LogMelSpectrogram>,
        input_rate_hz: u32,
        policy: ClampPolicy,
    ) -> Result<Self, StreamError> {
        let resampler = StreamResampler::new(input_rate_hz, mel.config().sampling_rate)?;
        // Clips shorter than the window always have padding frames in the global maximum.
        let running_max = max_of(&mel.padding_frame());
        Ok(Self {
            encoder,
            mel,
            policy,
            resampler,
            samples: Vec::new(),
            raw: Vec::new(),
            running_max,
            chunks: Vec::new(),
        })
    }

    /// Samples at the mel rate received so far.
    pub fn samples_received(&self) -> usize {
        self.samples.len()
    }

    /// Chunks encoded so far.
    pub fn chunks_encoded(&self) -> usize {
        self.chunks.len()
    }

    /// Layer outputs of encoded chunk `k` before pooling, `[rows_after_conv, d_model]`: what a caller
    /// that consumes chunks as they complete projects (`AudioEncoder::project`).
    pub fn chunk_hidden(&self, k: usize) -> Option<&Tensor> {
        self.chunks.get(k).map(|c| &c.hidden)
    }

    /// Adds mono samples at the input rate; encodes the chunks they complete. Returns how many.
    pub fn push(&mut self, input: &[f32]) -> Result<usize, StreamError> {
        let limit = self.mel.config().n_samples();
        let mut resampled = Vec::new();
        self.resampler.push(input, &mut resampled)?;
        // The reference truncates to the window; later samples cannot change anything.
        let room = limit.saturating_sub(self.samples.len());
        self.samples
            .extend_from_slice(&resampled[..resampled.len().min(room)]);
        let n_mels = self.mel.config().feature_size;
        let done = self.raw.len() / n_mels;
        let ready = self.mel.final_frames(self.samples.len());
        if ready > done {
            let signal = PaddedSignal::new(&self.samples, self.mel.config());
            let start = self.raw.len();
            self.mel.raw_frames(&signal, done..ready, &mut self.raw);
            self.running_max = self.running_max.max(max_of(&self.raw[start..]));
        }
        let cl = self.encoder.chunk_frames();
        let before = self.chunks.len();
        while (self.chunks.len() + 1) * cl <= ready {
            let k = self.chunks.len();
            let chunk = self.encode(k * cl..(k + 1) * cl, self.running_max)?;
            self.chunks.push(chunk);
        }
        Ok(self.chunks.len() - before)
    }

    /// Re-encodes the early chunks that the running maximum has made stale so far (what `finish`
    /// does under [`ClampPolicy::Exact`] with the final maximum) and returns their indices, so that
    /// a caller can redo the work that depends on them while the audio still arrives. A chunk
    /// refreshed now is stale at `finish` only if the maximum rises again.
    pub fn refresh_stale(&mut self) -> Result<Vec<usize>, StreamError> {
        let (log_max, floor) = (self.running_max, self.running_max - 8.0);
        let cl = self.encoder.chunk_frames();
        let mut refreshed = Vec::new();
        for k in 0..self.chunks.len() {
            let c = &self.chunks[k];
            if c.log_max < log_max && c.raw_min < floor {
                self.chunks[k] = self.encode(k * cl..(k + 1) * cl, log_max)?;
                refreshed.push(k);
            }
        }
        Ok(refreshed)
    }

    /// Ends the clip: flushes the resampler, encodes the rest, pools and projects.
    pub fn finish(mut self) -> Result<StreamOutput, StreamError> {
        let mut tail = Vec::new();
        self.resampler.finish(&mut tail)?;
        let room = self
            .mel
            .config()
            .n_samples()
            .saturating_sub(self.samples.len());
        self.samples
            .extend_from_slice(&tail[..tail.len().min(room)]);
        let log_max = self.mel.complete_raw(&self.samples, &mut self.raw)?;
        let frames = self.mel.config().valid_frames(self.samples.len());
        let mut stats = StreamStats {
            chunks_early: self.chunks.len(),
            ..StreamStats::default()
        };
        let cl = self.encoder.chunk_frames();
        let floor = log_max - 8.0;
        let mut stale_chunks = Vec::new();
        for k in 0..self.chunks.len() {
            let c = &self.chunks[k];
            if c.log_max < log_max && c.raw_min < floor {
                stale_chunks.push(k);
                stats.chunks_stale += 1;
                stats.max_shortfall = stats.max_shortfall.max(log_max - c.log_max);
                if self.policy == ClampPolicy::Exact {
                    self.chunks[k] = self.encode(k * cl..(k + 1) * cl, log_max)?;
                    stats.chunks_reencoded += 1;
                }
            }
        }
        let mut start = self.chunks.len() * cl;
        while start < frames {
            let end = (start + cl).min(frames);
            let chunk = self.encode(start..end, log_max)?;
            self.chunks.push(chunk);
            stats.chunks_at_finish += 1;
            start = end;
        }
        let hidden: Vec<&Tensor> = self.chunks.iter().map(|c| &c.hidden).collect();
        let embeds = self.encoder.project(&Tensor::cat(&hidden, 0)?)?;
        let n_mels = self.mel.config().feature_size;
        let features = self.mel.finalize(&self.raw[..frames * n_mels], log_max);
        Ok(StreamOutput {
            embeds,
            features,
            stats,
            stale_chunks,
        })
    }

    fn encode(
        &self,
        frames: std::ops::Range<usize>,
        log_max: f32,
    ) -> Result<EncodedChunk, StreamError> {
        let n_mels = self.mel.config().feature_size;
        let raw = &self.raw[frames.start * n_mels..frames.end * n_mels];
        let features = self.mel.finalize(raw, log_max);
        let hidden = self
            .encoder
            .encode_chunk(&features.to_tensor(self.encoder.device())?)?;
        Ok(EncodedChunk {
            hidden,
            log_max,
            raw_min: raw.iter().copied().fold(f32::INFINITY, f32::min),
        })
    }
}
