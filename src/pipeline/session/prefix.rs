//! The host side of a session's prefix: the camera frame decoded, resized and patchified, the
//! driving prompt up to `<|audio_bos|>` rendered and tokenized, its TMRoPE positions. The WebSocket
//! steps prepare it on tokio's blocking pool before the step reaches the engine, so the worker only
//! runs the vision tower and the prefill on it.

use std::time::Instant;

use super::{driving_conversation, ms, prompt_ids, PrefixSpec};
use crate::model::audio_encoder::output_len;
use crate::model::text::Positions3;
use crate::pipeline::media::{prepare, PreparedMedia};
use crate::pipeline::prefix_cache::MediaDigests;
use crate::pipeline::request::{Conversation, RequestOptions};
use crate::pipeline::{PipelineError, Preprocessor, Timings};
use crate::prompt::conversation::{Message, Part};
use crate::prompt::placeholders::PlaceholderCounts;

/// A session prefix ready for the model.
pub struct PreparedPrefix {
    pub(super) spec: PrefixSpec,
    /// The frame, preprocessed (no audio: the command's comes later).
    pub(super) media: PreparedMedia,
    pub(super) digests: MediaDigests,
    /// The prefix's ids and positions, up to (not including) the first audio token.
    pub(super) ids: Vec<u32>,
    pub(super) positions: Positions3,
    /// TMRoPE position of the first audio token (all three axes).
    pub(super) audio_start: i64,
    pub(super) image_grids: Vec<[usize; 3]>,
    /// When the preparation started, and `preprocess_ms`.
    pub(super) start: Instant,
    pub(super) timings: Timings,
}

impl PreparedPrefix {
    /// Prepares the prefix of `spec` (the frame's media, the prompt's ids and positions).
    pub fn new(pre: &Preprocessor, spec: &PrefixSpec) -> Result<Self, PipelineError> {
        let start = Instant::now();
        pre.note_thread();
        let opts = RequestOptions {
            min_pixels: spec.min_pixels,
            max_pixels: spec.max_pixels,
            ..RequestOptions::default()
        };
        let conversation = driving_conversation(pre, spec, None, None)?;
        let visual: Conversation = conversation
            .iter()
            .map(|m| Message {
                role: m.role.clone(),
                parts: m
                    .parts
                    .iter()
                    .filter(|part| !matches!(part, Part::Audio(_)))
                    .cloned()
                    .collect(),
            })
            .collect();
        let media = prepare(&visual, &pre.processors, &pre.limits, &opts)?;
        // Any audio length gives the same ids and positions before the audio: use the shortest.
        let frames_for_one_row = (1..).find(|&f| output_len(f) == 1).unwrap_or(4);
        let counts = PlaceholderCounts {
            audio_tokens: vec![1],
            ..media.counts.clone()
        };
        let image_grids = media
            .images
            .as_ref()
            .map(|i| i.grid_thw.clone())
            .unwrap_or_default();
        let (ids, positions, _) = prompt_ids(
            pre,
            &conversation,
            &counts,
            &image_grids,
            frames_for_one_row,
        )?;
        // The prefix alone must fit the context; the whole command is checked at its end.
        pre.check_context(ids.len(), 0)?;
        let special = &pre.tokenizer.special;
        let at = ids
            .iter()
            .position(|&t| t == special.audio_pad)
            .filter(|&i| i > 0 && ids[i - 1] == special.audio_bos)
            .ok_or_else(|| {
                PipelineError::InvalidRequest(
                    "the driving prompt has no <|audio_bos|><|AUDIO|> after its prefix".into(),
                )
            })?;
        let digests = MediaDigests::of(&media);
        Ok(Self {
            spec: spec.clone(),
            digests,
            audio_start: positions.t[at],
            positions: positions.slice(0, at),
            ids: ids[..at].to_vec(),
            media,
            image_grids,
            start,
            timings: Timings {
                preprocess_ms: ms(start),
                ..Timings::default()
            },
        })
    }

    /// The spec it was prepared for.
    pub fn spec(&self) -> &PrefixSpec {
        &self.spec
    }
}
