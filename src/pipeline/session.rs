//! Incremental prefill for a driving session: the driving prompt (system, camera image, spoken
//! command, text — in that order) is prefilled piece by piece as its inputs become known, so that after
//! the user stops talking only the audio tail, the closing text and generation remain.
//!
//! 1. **Prefix** — system prompt, latest camera frame and the template text up to and including
//!    `<|audio_bos|>`, prefilled into the session's [`KvCache`] as soon as a frame arrives. Its host
//!    work ([`PreparedPrefix`]: the frame decoded and resized, the text tokenized) is done before the
//!    step reaches the model's thread when the server drives the session.
//! 2. **Audio** — every completed `2·n_window`-frame chunk (`StreamingAudioEncoder`) is pooled,
//!    projected and appended at its TMRoPE positions: audio after the image gets consecutive positions
//!    from the one after the prefix, whatever the clip's length, so they are known in advance.
//! 3. **End** — the tail chunk, `<|audio_eos|>` and the closing text in one forward, then the pipeline's
//!    decode loop and plan parsing, exactly as [`Pipeline::plan`]. The whole prompt's ids and
//!    `rope_index` are recomputed and checked against what was cached; anything that differs is
//!    re-prefilled (so the result never depends on the check passing).
//!
//! The log-mel floor (whole-clip max − 8) is the one non-causal step: under [`ClampPolicy::Exact`] the
//! chunks it made stale are re-encoded as soon as the running maximum rises (while the user still
//! speaks; a rise in the last frames is caught at the end), and the cache is truncated back to their
//! first row and re-prefilled from there; under [`ClampPolicy::Running`] they are kept (no extra work,
//! embeddings differ from the one-shot path where the floor moved). [`SessionStats`] reports which
//! happened.

mod job;
mod prefix;
mod rows;
#[cfg(test)]
mod tests;

use std::ops::ControlFlow;
use std::sync::Arc;
use std::time::Instant;

use candle_core::Tensor;
use serde::Serialize;

pub use crate::model::audio_stream::ClampPolicy;
pub use job::{PrefixReport, SessionJob, SessionStep, StepReport};
pub use prefix::PreparedPrefix;

use super::multimodal::Embeddings;
use super::plan::plan_conversation;
use super::request::{
    AudioInput, Conversation, EncodedMedia, MediaInput, PlanInputs, PlanRequest, RequestOptions,
};
use super::{Pipeline, PipelineError, PlanOutput, Prefilled, Preprocessor, Timings};
use crate::audio::mel::LogMelSpectrogram;
use crate::audio::wav::AudioClip;
use crate::model::audio_stream::StreamError;
use crate::model::kv_cache::KvCache;
use crate::model::rope::RopeInputs;
use crate::model::text::Positions3;
use crate::prompt::conversation::Part;
use crate::prompt::placeholders::PlaceholderCounts;
use rows::{first_row_of_chunk, AudioRows};

/// A camera frame of the session; frames compare by sequence number (the session numbers them).
#[derive(Debug, Clone)]
pub struct SessionFrame {
    pub seq: u64,
    pub image: Arc<EncodedMedia>,
    /// Capture time on the client's clock, seconds.
    pub timestamp_s: f64,
    /// The car's state when the frame was taken (validated), if the client sent it.
    pub ego: Option<crate::plan::ego::EgoState>,
}

impl PartialEq for SessionFrame {
    fn eq(&self, other: &Self) -> bool {
        self.seq == other.seq
    }
}

/// What the cached prefix is built from.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PrefixSpec {
    /// The camera frame; a prompt without an image when `None`.
    pub frame: Option<SessionFrame>,
    /// The driving system prompt when `None`.
    pub system: Option<String>,
    pub min_pixels: Option<usize>,
    pub max_pixels: Option<usize>,
}

/// A spoken command as it starts.
#[derive(Debug, Clone, PartialEq)]
pub struct CommandSpec {
    /// Rate of the samples that [`DrivingSession::push_audio`] will receive (resampled inside).
    pub input_rate_hz: u32,
    /// The text after the audio; the driving user prompt when `None`.
    pub prompt: Option<String>,
    /// Generation options (the pixel bounds live in [`PrefixSpec`]).
    pub options: RequestOptions,
    /// The ego state and timestamps the plan is made from. The ego state renders into the text after
    /// the audio, so it never changes the cached prefix.
    pub inputs: PlanInputs,
}

/// How a command's prompt reached the cache, for latency accounting and the clamp measurement.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct SessionStats {
    /// Tokens of the prefix (system, image, text up to `<|audio_bos|>`).
    pub prefix_tokens: usize,
    /// Audio embedding rows in the prompt.
    pub audio_rows: usize,
    /// Rows prefilled while the audio was still arriving.
    pub rows_streamed: usize,
    /// Of those, rows prefilled again at the end (stale chunks under `Exact`, or a failed check).
    pub rows_redone: usize,
    /// Chunks encoded before the end, stale under the final log-mel maximum, re-encoded.
    pub chunks_early: usize,
    pub chunks_stale: usize,
    pub chunks_reencoded: usize,
    /// Under `Exact`: chunks re-encoded while the audio arrived because the running maximum rose
    /// (counted once per re-encoding), and the rows prefilled again for them.
    pub chunks_refreshed: usize,
    pub rows_refreshed: usize,
    /// Tokens prefilled after `command_end` (tail audio, redone rows, closing text).
    pub tokens_after_end: usize,
    /// Whether ids and positions of the cached part equalled the full prompt's (`rope_index`).
    pub positions_checked: bool,
}

/// The result of a command: the plan as [`Pipeline::plan`] gives it, and how it was prefilled.
#[derive(Debug, Clone, Serialize)]
pub struct SessionPlan {
    #[serde(flatten)]
    pub output: PlanOutput,
    pub session: SessionStats,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SessionConfig {
    pub clamp_policy: ClampPolicy,
}

impl Default for SessionConfig {
    fn default() -> Self {
        Self {
            clamp_policy: ClampPolicy::Exact,
        }
    }
}

struct Prefix {
    spec: PrefixSpec,
    ids: Vec<u32>,
    positions: Positions3,
    /// TMRoPE position of the first audio token (all three axes).
    audio_start: i64,
    image_tokens: Vec<usize>,
    image_grids: Vec<[usize; 3]>,
    /// Kept for a re-prefill from scratch should the final check fail.
    image_embeds: Option<Tensor>,
}

struct Command {
    spec: CommandSpec,
    rows: AudioRows,
    /// Mono samples at the input rate (the acoustic arousal reads them).
    samples: Vec<f32>,
    /// Audio rows in the cache after the prefix.
    rows_cached: usize,
    /// Chunks re-encoded, and rows prefilled again, while the audio arrived (`Exact`).
    chunks_refreshed: usize,
    rows_refreshed: usize,
}

/// One session's model state: the cached prefix and the command being spoken. Lives on the engine's
/// worker thread while a step runs (see [`SessionJob`]).
pub struct DrivingSession {
    config: SessionConfig,
    cache: Option<KvCache>,
    prefix: Option<Prefix>,
    command: Option<Command>,
    mel: Option<Arc<LogMelSpectrogram>>,
    /// The last command's logits after its prompt, for the parity tests.
    #[cfg(test)]
    first_logits: Vec<f32>,
}

impl DrivingSession {
    pub fn new(config: SessionConfig) -> Self {
        Self {
            config,
            cache: None,
            prefix: None,
            command: None,
            mel: None,
            #[cfg(test)]
            first_logits: Vec::new(),
        }
    }

    /// Tokens in the cache now.
    pub fn cached_tokens(&self) -> usize {
        self.cache.as_ref().map_or(0, KvCache::seq_len)
    }

    pub fn has_command(&self) -> bool {
        self.command.is_some()
    }

    /// Drops everything (after a contained panic left the state unknown).
    pub fn reset(&mut self) {
        self.cache = None;
        self.prefix = None;
        self.command = None;
    }

    /// Makes the cache hold exactly the prefix of `spec`, prefilling it unless it already does. A
    /// command in progress is dropped.
    pub fn prepare_prefix(
        &mut self,
        p: &Pipeline,
        spec: &PrefixSpec,
    ) -> Result<PrefixReport, PipelineError> {
        self.use_prefix(p, spec, None)
    }

    /// Whether the cache holds the prefix of `spec` now (a step on it needs no preparation).
    pub fn holds_prefix(&self, spec: &PrefixSpec) -> bool {
        self.cache.is_some() && self.prefix.as_ref().is_some_and(|p| p.spec == *spec)
    }

    /// What a failed [`DrivingSession::prepare_prefix`] leaves: no command, no prefix (the steps
    /// call it when the prefix failed in its preparation, before the model).
    pub fn prefix_failed(&mut self) {
        self.command = None;
        self.prefix = None;
    }

    /// [`DrivingSession::prepare_prefix`], the host work done already where `prepared` is `spec`'s.
    pub(crate) fn use_prefix(
        &mut self,
        p: &Pipeline,
        spec: &PrefixSpec,
        prepared: Option<&PreparedPrefix>,
    ) -> Result<PrefixReport, PipelineError> {
        self.command = None;
        if let (Some(prefix), Some(cache)) = (&self.prefix, &mut self.cache) {
            if prefix.spec == *spec {
                cache.truncate(prefix.ids.len());
                return Ok(PrefixReport {
                    tokens: prefix.ids.len(),
                    rebuilt: false,
                    timings: Timings::default(),
                });
            }
        }
        self.prefix = None;
        let here;
        let prepared = match prepared.filter(|prepared| prepared.spec == *spec) {
            Some(prepared) => prepared,
            None => {
                here = PreparedPrefix::new(&p.preprocessor, spec)?;
                &here
            }
        };
        let start = prepared.start;
        let mut timings = prepared.timings;
        let (prefix, embeds) = build_prefix(p, prepared, &mut timings)?;
        let cache = self.cache.get_or_insert_with(|| p.thinker.text.new_cache());
        cache.truncate(0);
        let t = Instant::now();
        p.thinker
            .prefill(&embeds.unsqueeze(0)?, &prefix.positions, cache)?;
        timings.prefill_ms = ms(t);
        timings.total_ms = ms(start);
        let tokens = prefix.ids.len();
        self.prefix = Some(prefix);
        Ok(PrefixReport {
            tokens,
            rebuilt: true,
            timings,
        })
    }

    /// Opens a command on the prefix of `prefix` (prefilled now if it is not the cached one).
    pub fn start_command(
        &mut self,
        p: &Pipeline,
        prefix: &PrefixSpec,
        spec: CommandSpec,
    ) -> Result<PrefixReport, PipelineError> {
        self.open_command(p, prefix, spec, None)
    }

    /// [`DrivingSession::start_command`] with the prefix's host work done already where
    /// `prepared` is `prefix`'s.
    pub(crate) fn open_command(
        &mut self,
        p: &Pipeline,
        prefix: &PrefixSpec,
        spec: CommandSpec,
        prepared: Option<&PreparedPrefix>,
    ) -> Result<PrefixReport, PipelineError> {
        let report = self.use_prefix(p, prefix, prepared)?;
        let mel = self
            .mel
            .get_or_insert_with(|| {
                Arc::new(LogMelSpectrogram::new(
                    p.preprocessor.processors.mel.config().clone(),
                ))
            })
            .clone();
        let rows = AudioRows::new(
            p.thinker.audio.clone(),
            mel,
            spec.input_rate_hz,
            self.config.clamp_policy,
        )
        .map_err(stream_error)?;
        self.command = Some(Command {
            spec,
            rows,
            samples: Vec::new(),
            rows_cached: 0,
            chunks_refreshed: 0,
            rows_refreshed: 0,
        });
        Ok(report)
    }

    /// Adds mono samples of the open command; appends the rows of every chunk they complete.
    /// Returns the audio rows cached so far.
    pub fn push_audio(&mut self, p: &Pipeline, samples: &[f32]) -> Result<usize, PipelineError> {
        let (Some(command), Some(prefix), Some(cache)) =
            (&mut self.command, &self.prefix, &mut self.cache)
        else {
            return Err(no_command());
        };
        let max_s = p.preprocessor.limits.audio.max_duration_s;
        let duration_s =
            (command.samples.len() + samples.len()) as f64 / command.spec.input_rate_hz as f64;
        if duration_s > max_s {
            return Err(PipelineError::InvalidRequest(format!(
                "{duration_s:.1} s of audio exceeds the limit of {max_s:.1} s"
            )));
        }
        command.samples.extend_from_slice(samples);
        let new = command
            .rows
            .push(samples, command.rows_cached)
            .map_err(stream_error)?;
        if let Some(new) = new {
            command.chunks_refreshed += new.refreshed;
            command.rows_refreshed += command.rows_cached - new.from;
            let n = new.rows.dim(0)?;
            cache.truncate(prefix.ids.len() + new.from);
            let start = prefix.audio_start + new.from as i64;
            let embeds = new.rows.to_dtype(p.thinker.text.dtype())?.unsqueeze(0)?;
            p.thinker
                .prefill(&embeds, &Positions3::text(start, n), cache)?;
            command.rows_cached = new.from + n;
        }
        Ok(command.rows_cached)
    }

    /// Drops the open command; the cache goes back to the prefix.
    pub fn cancel_command(&mut self) {
        self.command = None;
        self.rewind();
    }

    /// Ends the command: the rest of the prompt, generation and the plan. The cache goes back to the
    /// prefix afterwards, whatever happened.
    pub fn finish_command(
        &mut self,
        p: &Pipeline,
        on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
    ) -> Result<SessionPlan, PipelineError> {
        let command = self.command.take().ok_or_else(no_command)?;
        let result = self.finish(p, command, on_text);
        self.rewind();
        result
    }

    fn rewind(&mut self) {
        if let (Some(prefix), Some(cache)) = (&self.prefix, &mut self.cache) {
            cache.truncate(prefix.ids.len());
        }
    }

    fn finish(
        &mut self,
        p: &Pipeline,
        command: Command,
        on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
    ) -> Result<SessionPlan, PipelineError> {
        let start = Instant::now();
        let mut timings = Timings::default();
        let (Some(prefix), Some(cache)) = (&self.prefix, &mut self.cache) else {
            return Err(no_command());
        };
        let Command {
            spec,
            rows,
            samples,
            rows_cached,
            chunks_refreshed,
            rows_refreshed,
        } = command;
        if samples.is_empty() {
            return Err(PipelineError::InvalidRequest(
                "the command has no audio".into(),
            ));
        }
        // Rows from the first re-encoded chunk on changed (and, the decoder being causal, so did the
        // keys and values of everything after them).
        let t = Instant::now();
        let out = rows.finish().map_err(stream_error)?;
        timings.audio_encoder_ms = ms(t);
        let n_rows = out.embeds.dim(0)?;
        let mut keep_rows = rows_cached.min(n_rows);
        if self.config.clamp_policy == ClampPolicy::Exact {
            if let Some(&k) = out.stale_chunks.first() {
                keep_rows = keep_rows.min(first_row_of_chunk(&p.thinker.audio, k));
            }
        }
        let t = Instant::now();
        let conversation = driving_conversation(
            &p.preprocessor,
            &prefix.spec,
            spec.prompt.as_deref(),
            spec.inputs.ego.as_ref(),
        )?;
        let counts = PlaceholderCounts {
            audio_tokens: vec![n_rows],
            image_tokens: prefix.image_tokens.clone(),
            videos: Vec::new(),
        };
        let (ids, positions, rope_delta) = prompt_ids(
            &p.preprocessor,
            &conversation,
            &counts,
            &prefix.image_grids,
            out.features.n_frames,
        )?;
        p.preprocessor
            .check_context(ids.len(), spec.options.generate.max_new_tokens)?;
        let checked = prefix.matches(&ids, &positions, n_rows, p.tokenizer().special.audio_pad);
        if !checked {
            tracing::warn!("the cached prefix differs from the full prompt; prefilling it again");
        }
        let pl = prefix.ids.len();
        let keep = if checked { pl + keep_rows } else { 0 };
        let first_row = keep.saturating_sub(pl);
        let embeddings = Embeddings {
            audio: if n_rows > first_row {
                Some(out.embeds.narrow(0, first_row, n_rows - first_row)?)
            } else {
                None
            },
            image: if keep < pl {
                prefix.image_embeds.clone()
            } else {
                None
            },
            video: None,
        };
        let fused = p.fuse(&ids[keep..], &embeddings)?;
        timings.preprocess_ms = ms(t);
        let t = Instant::now();
        cache.truncate(keep);
        let hidden = p.thinker.prefill(
            &fused.unsqueeze(0)?,
            &positions.slice(keep, ids.len()),
            cache,
        )?;
        let first_logits = p.thinker.last_logits(&hidden)?;
        timings.prefill_ms = ms(t);
        #[cfg(test)]
        {
            self.first_logits = first_logits.clone();
        }
        let stats = SessionStats {
            prefix_tokens: pl,
            audio_rows: n_rows,
            rows_streamed: rows_cached,
            rows_redone: rows_cached - if checked { keep_rows } else { 0 },
            chunks_early: out.stats.chunks_early,
            chunks_stale: out.stats.chunks_stale,
            chunks_reencoded: out.stats.chunks_reencoded,
            chunks_refreshed,
            rows_refreshed,
            tokens_after_end: ids.len() - keep,
            positions_checked: checked,
        };
        // The clone shares the cache's buffers: decoding writes only past the prompt, and the session
        // truncates back to its prefix afterwards.
        let prefilled = Prefilled {
            ids,
            first_logits,
            cache: cache.clone(),
            rope_delta,
            start,
            timings,
        };
        let generation = p.decode(
            prefilled,
            &spec.options.generate,
            spec.options
                .constrain_cot
                .unwrap_or(p.constrain_cot_by_default),
            None,
            on_text,
        )?;
        let clip = AudioClip {
            samples,
            sample_rate_hz: spec.input_rate_hz,
        };
        let output = p.finish_plan(generation, Some((&clip, "audio")), &spec.inputs)?;
        Ok(SessionPlan {
            output,
            session: stats,
        })
    }
}

impl Prefix {
    /// Whether the full prompt starts with this prefix's ids and positions, followed by `n_rows` audio
    /// tokens at consecutive positions from `audio_start`.
    fn matches(&self, ids: &[u32], positions: &Positions3, n_rows: usize, audio_pad: u32) -> bool {
        let pl = self.ids.len();
        if ids.len() < pl + n_rows || ids[..pl] != self.ids[..] {
            return false;
        }
        if positions.slice(0, pl) != self.positions {
            return false;
        }
        (0..n_rows).all(|i| {
            let q = pl + i;
            let want = self.audio_start + i as i64;
            ids[q] == audio_pad
                && positions.t[q] == want
                && positions.h[q] == want
                && positions.w[q] == want
        })
    }
}

/// A prepared prefix through the vision tower, and its input embeddings.
fn build_prefix(
    p: &Pipeline,
    prepared: &PreparedPrefix,
    timings: &mut Timings,
) -> Result<(Prefix, Tensor), PipelineError> {
    let embeddings = p.encode(&prepared.media, &prepared.digests, timings, None)?;
    let embeds = p.fuse(&prepared.ids, &embeddings)?;
    Ok((
        Prefix {
            spec: prepared.spec.clone(),
            ids: prepared.ids.clone(),
            positions: prepared.positions.clone(),
            audio_start: prepared.audio_start,
            image_tokens: prepared.media.counts.image_tokens.clone(),
            image_grids: prepared.image_grids.clone(),
            image_embeds: embeddings.image,
        },
        embeds,
    ))
}

/// Ids (placeholders expanded), positions and `rope_deltas` of a driving conversation.
fn prompt_ids(
    pre: &Preprocessor,
    conversation: &Conversation,
    counts: &PlaceholderCounts,
    image_grids: &[[usize; 3]],
    audio_frames: usize,
) -> Result<(Vec<u32>, Positions3, i64), PipelineError> {
    let ids = pre.prompt_ids(conversation, counts)?;
    let (positions, rope_delta) = pre.positions(
        &ids,
        &RopeInputs {
            image_grid_thw: image_grids,
            audio_feature_lengths: &[audio_frames],
            ..RopeInputs::default()
        },
    )?;
    Ok((ids, positions, rope_delta))
}

/// The conversation [`Pipeline::plan`] builds for this prefix and prompt (the audio part's samples
/// are not read: rendering needs only its place).
fn driving_conversation(
    pre: &Preprocessor,
    spec: &PrefixSpec,
    prompt: Option<&str>,
    ego: Option<&crate::plan::ego::EgoState>,
) -> Result<Conversation, PipelineError> {
    let placeholder = AudioClip {
        samples: Vec::new(),
        sample_rate_hz: pre.processors.mel.config().sampling_rate,
    };
    let req = PlanRequest {
        image: spec.frame.as_ref().map(|f| (*f.image).clone()),
        audio: Some(AudioInput::Samples(placeholder.clone())),
        prompt: prompt.map(str::to_string),
        system: spec.system.clone(),
        inputs: PlanInputs {
            ego: ego.cloned(),
            ..PlanInputs::default()
        },
        ..PlanRequest::default()
    };
    let conversation = plan_conversation(&req, Some(placeholder))?;
    debug_assert!(conversation
        .iter()
        .flat_map(|m| &m.parts)
        .any(|part| matches!(part, Part::Audio(MediaInput::Audio(_)))));
    Ok(conversation)
}

fn no_command() -> PipelineError {
    PipelineError::InvalidRequest("no command is open in this session".into())
}

fn stream_error(e: StreamError) -> PipelineError {
    match e {
        StreamError::Resample(e) => PipelineError::Resample(e),
        StreamError::Mel(e) => PipelineError::Features(e),
        StreamError::Encoder(e) => PipelineError::AudioEncoder(e),
        StreamError::Tensor(e) => PipelineError::Compute(e),
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
