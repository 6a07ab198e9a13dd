//! A command's audio embedding rows as its chunks complete: the streaming encoder's chunk outputs,
//! pooled in pairs and projected (`AudioEncoder::project`) as soon as both rows of a pair exist. With
//! an odd `n_window` a pair straddles two chunks (as the reference's whole-clip pooling does), so its
//! first row waits for the next chunk.

use std::sync::Arc;

use candle_core::Tensor;

use crate::audio::mel::LogMelSpectrogram;
use crate::model::audio_encoder::AudioEncoder;
use crate::model::audio_stream::{ClampPolicy, StreamError, StreamOutput, StreamingAudioEncoder};

pub(super) struct AudioRows {
    stream: StreamingAudioEncoder,
    encoder: Arc<AudioEncoder>,
    /// Chunks whose layer outputs were consumed.
    taken: usize,
    /// A layer-output row still waiting for its pair.
    carry: Option<Tensor>,
}

impl AudioRows {
    pub fn new(
        encoder: Arc<AudioEncoder>,
        mel: Arc<LogMelSpectrogram>,
        input_rate_hz: u32,
        policy: ClampPolicy,
    ) -> Result<Self, StreamError> {
        Ok(Self {
            stream: StreamingAudioEncoder::new(encoder.clone(), mel, input_rate_hz, policy)?,
            encoder,
            taken: 0,
            carry: None,
        })
    }

    /// Adds samples at the input rate; returns the embedding rows `[n, output_dim]` that became final
    /// (none until a chunk completes).
    pub fn push(&mut self, samples: &[f32]) -> Result<Option<Tensor>, StreamError> {
        self.stream.push(samples)?;
        let mut hidden: Vec<Tensor> = self.carry.take().into_iter().collect();
        while let Some(h) = self.stream.chunk_hidden(self.taken) {
            hidden.push(h.clone());
            self.taken += 1;
        }
        if hidden.is_empty() {
            return Ok(None);
        }
        let hidden = Tensor::cat(&hidden, 0)?;
        let rows = hidden.dim(0)?;
        if rows % 2 == 1 {
            self.carry = Some(hidden.narrow(0, rows - 1, 1)?);
        }
        if rows < 2 {
            return Ok(None);
        }
        Ok(Some(self.encoder.project(&hidden)?))
    }

    /// Ends the clip: the whole clip's embeddings and features (see `StreamingAudioEncoder::finish`).
    pub fn finish(self) -> Result<StreamOutput, StreamError> {
        self.stream.finish()
    }
}
