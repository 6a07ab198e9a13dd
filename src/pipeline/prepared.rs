//! What the [`Preprocessor`](super::Preprocessor) hands the model's worker: a request whose host
//! work is done — token ids with their placeholders expanded, TMRoPE positions, the media as
//! preprocessed CPU buffers (pixels, log-mel features) with their digests, the prefix-cache cuts —
//! and what its generation is turned into. The worker only runs the encoders and the decoder on it.

use std::time::Instant;

use super::media::PreparedMedia;
use super::prefix_cache::{MediaDigests, PrefixKey};
use super::request::{PlanInputs, RequestOptions};
use super::Timings;
use crate::audio::wav::AudioClip;
use crate::model::text::Positions3;
use crate::plan::ego::EgoState;

/// A prompt after the host work, before any model call.
#[derive(Clone)]
pub struct PreparedPrompt {
    pub ids: Vec<u32>,
    /// The media in order of appearance, preprocessed, on the host.
    pub media: PreparedMedia,
    /// One per media item: the encoder cache's and the prefix cache's keys.
    pub digests: MediaDigests,
    pub positions: Positions3,
    pub rope_delta: i64,
    /// Where the prompt may be cut for the prefix cache.
    pub cuts: Vec<PrefixKey>,
    /// When its preparation started: the request's start for `ttft_ms` and `total_ms`.
    pub start: Instant,
    /// `preprocess_ms` filled in; the model's parts are added by the worker.
    pub timings: Timings,
}

/// What a finished generation is turned into.
#[derive(Clone)]
pub enum Finish {
    /// A chat generation: its text parsed as a plan, checked from the `ego` extension.
    Chat { ego: Option<EgoState> },
    /// A driving request: the plan, with the command's acoustic arousal (its samples and their name)
    /// and the inputs (ego state, timestamps) it was made from.
    Plan {
        audio: Option<(AudioClip, String)>,
        inputs: PlanInputs,
    },
}

/// A chat or driving request ready for the model.
#[derive(Clone)]
pub struct PreparedRequest {
    pub prompt: PreparedPrompt,
    pub options: RequestOptions,
    pub finish: Finish,
}

impl PreparedRequest {
    /// Prompt tokens, placeholders expanded.
    pub fn prompt_tokens(&self) -> usize {
        self.prompt.ids.len()
    }
}

// A summary: the pixel and feature buffers are far too long to print.
impl std::fmt::Debug for PreparedRequest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let media = &self.prompt.media;
        f.debug_struct("PreparedRequest")
            .field("prompt_tokens", &self.prompt.ids.len())
            .field("images", &media.counts.image_tokens.len())
            .field("audios", &media.audios.len())
            .field("videos", &media.videos.len())
            .field("options", &self.options)
            .field(
                "finish",
                &match self.finish {
                    Finish::Chat { .. } => "chat",
                    Finish::Plan { .. } => "plan",
                },
            )
            .finish()
    }
}
