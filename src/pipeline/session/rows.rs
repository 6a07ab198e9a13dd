//! A command's audio embedding rows as its chunks complete: the streaming encoder's chunk outputs,
//! pooled in pairs and projected (`AudioEncoder::project`) once both rows of a pair exist. With an
//! odd `n_window` a pair straddles two chunks (as the reference's whole-clip pooling does), so the
//! last row of such a chunk waits for the next one.

use std::sync::Arc;

use candle_core::Tensor;

use crate::audio::mel::LogMelSpectrogram;
use crate::model::audio_encoder::{rows_after_conv, AudioEncoder};
use crate::model::audio_stream::{ClampPolicy, StreamError, StreamOutput, StreamingAudioEncoder};

pub(super) struct AudioRows {
    stream: StreamingAudioEncoder,
    encoder: Arc<AudioEncoder>,
    policy: ClampPolicy,
    /// Layer-output rows of a full chunk.
    chunk_rows: usize,
}

/// Index of the first embedding row that chunk `k` feeds (pairs are pooled across the whole clip).
pub(super) fn first_row_of_chunk(encoder: &AudioEncoder, k: usize) -> usize {
    k * rows_after_conv(encoder.chunk_frames()) / 2
}

/// Rows that became final in one push.
pub(super) struct NewRows {
    /// Index of the first row in `rows` (earlier rows changed when it is below the caller's count).
    pub from: usize,
    /// `[n, output_dim]`.
    pub rows: Tensor,
    /// Early chunks re-encoded because the running log-mel maximum rose.
    pub refreshed: usize,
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
            chunk_rows: rows_after_conv(encoder.chunk_frames()),
            encoder,
            policy,
        })
    }

    /// Adds samples at the input rate, given the `cached` rows the caller holds. Returns the rows
    /// from the first one that is new or changed, if any. Under [`ClampPolicy::Exact`] chunks that a
    /// louder stretch made stale are re-encoded here, while the audio still arrives, so that the end
    /// of the command only has to redo what the final maximum changes.
    pub fn push(&mut self, samples: &[f32], cached: usize) -> Result<Option<NewRows>, StreamError> {
        self.stream.push(samples)?;
        let refreshed = match self.policy {
            ClampPolicy::Exact => self.stream.refresh_stale()?,
            ClampPolicy::Running => Vec::new(),
        };
        let from = refreshed.first().map_or(cached, |&k| {
            cached.min(first_row_of_chunk(&self.encoder, k))
        });
        let available = self.stream.chunks_encoded() * self.chunk_rows / 2;
        if available <= from {
            return Ok(None);
        }
        // Layer-output rows 2·from .. 2·available, across the chunks that hold them.
        let (start, end) = (2 * from, 2 * available);
        let mut hidden = Vec::new();
        for k in start / self.chunk_rows..end.div_ceil(self.chunk_rows) {
            let h = self
                .stream
                .chunk_hidden(k)
                .expect("rows below `available` belong to encoded chunks");
            let (lo, hi) = (
                start.max(k * self.chunk_rows),
                end.min((k + 1) * self.chunk_rows),
            );
            hidden.push(h.narrow(0, lo - k * self.chunk_rows, hi - lo)?);
        }
        let rows = self.encoder.project(&Tensor::cat(&hidden, 0)?)?;
        Ok(Some(NewRows {
            from,
            rows,
            refreshed: refreshed.len(),
        }))
    }

    /// Ends the clip: the whole clip's embeddings and features (see `StreamingAudioEncoder::finish`).
    pub fn finish(self) -> Result<StreamOutput, StreamError> {
        self.stream.finish()
    }
}
