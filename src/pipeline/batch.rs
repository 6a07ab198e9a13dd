//! Continuous batching on the pipeline's side: a prepared request ([`PreparedRequest`]: media,
//! placeholders, TMRoPE already done off this thread) becomes a [`Sequence`] — its prompt through the
//! encoders and its own KV cache — that the engine prefills a chunk at a time and then decodes one
//! token per step together with every other running sequence, in one batched decoder forward
//! ([`Pipeline::step`]), beside the next prompt chunk of a sequence still in its prefill.

use std::time::Instant;

use candle_core::{DType, Tensor};

use super::decoding::DecodeState;
use super::multimodal::EmbeddedPrompt;
use super::plan::PlanOutput;
use super::prefix_cache::PrefixKey;
use super::request::RequestOptions;
use super::{Finish, GenerateOutput, Pipeline, PipelineError, PreparedRequest, Timings};
use crate::generate::FinishReason;
use crate::model::kv_cache::KvCache;
use crate::model::text::Positions3;
use crate::model::thinker::PREFILL_CHUNK_TOKENS;

/// One request being served by batched decoding.
pub struct Sequence {
    prompt_ids: Vec<u32>,
    /// `[1, L, hidden]`.
    embeds: Tensor,
    positions: Positions3,
    rope_delta: i64,
    /// Where its prompt may be cut for the prefix cache (stored once prefilled).
    cuts: Vec<PrefixKey>,
    cache: KvCache,
    /// Prompt tokens already in the cache.
    prefilled: usize,
    decode: DecodeState,
    /// Logits the next token is sampled from (set by the prefill's last chunk, then by each step).
    logits: Option<Vec<f32>>,
    max_new_tokens: usize,
    start: Instant,
    timings: Timings,
    finish: Finish,
}

/// Rows of a step with a prompt chunk beside the decoded tokens: within `model::gemm`'s tiles, where
/// every row gets the result it gets alone (a decoded token's logits do not depend on the chunk).
pub const STEP_ROWS: usize = crate::model::linear::GEMM_MAX_ROWS;

/// One sequence's token of a step, or its own failure.
pub type TokenResult = Result<SequenceStep, PipelineError>;

/// What a step did.
#[derive(Debug)]
pub struct StepOutcome {
    /// One per sequence decoded, in order.
    pub tokens: Vec<TokenResult>,
    /// For the sequence prefilled (if one was): whether its prompt is all cached now, or its own
    /// failure.
    pub prefill_done: Option<Result<bool, PipelineError>>,
}

/// One token of one sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceStep {
    /// New text (empty when the token added none yet).
    pub delta: String,
    /// Set when the sequence is done.
    pub finish: Option<FinishReason>,
}

/// A finished sequence: its generation and the plan made of it.
pub struct SequenceOutput {
    pub generation: GenerateOutput,
    pub plan: crate::plan::Plan,
    /// Text the streamer still held at the end (already part of `generation.text`).
    pub tail: String,
}

impl Sequence {
    /// Prompt tokens, and whether they are all in the cache.
    pub fn prompt_tokens(&self) -> usize {
        self.prompt_ids.len()
    }

    pub fn is_prefilled(&self) -> bool {
        self.prefilled == self.prompt_ids.len()
    }

    /// Tokens its cache may hold: the prompt and every token it may generate.
    pub fn max_tokens(&self) -> usize {
        self.prompt_ids.len() + self.max_new_tokens
    }
}

impl Pipeline {
    /// A prepared request as a sequence: its media through the encoders, fused (no decoder work
    /// yet).
    pub fn start_sequence(&self, req: &PreparedRequest) -> Result<Sequence, PipelineError> {
        let prompt = self.embed_prompt(&req.prompt, None)?;
        self.sequence(prompt, &req.options, req.finish.clone())
    }

    fn sequence(
        &self,
        prompt: EmbeddedPrompt,
        options: &RequestOptions,
        finish: Finish,
    ) -> Result<Sequence, PipelineError> {
        let constrain = options
            .constrain_cot
            .unwrap_or(self.constrain_cot_by_default);
        let decode = DecodeState::new(self, &prompt.ids, &options.generate, constrain)?;
        let mut cache = self.thinker.text.new_cache();
        let prefilled = self.restore_prefix(&mut cache, &prompt.cuts)?;
        let mut timings = prompt.timings;
        timings.prefix_cached_tokens = prefilled;
        Ok(Sequence {
            embeds: prompt.embeds.unsqueeze(0)?,
            prompt_ids: prompt.ids,
            positions: prompt.positions,
            rope_delta: prompt.rope_delta,
            cuts: prompt.cuts,
            cache,
            prefilled,
            decode,
            logits: None,
            max_new_tokens: options.generate.max_new_tokens,
            start: prompt.start,
            timings,
            finish,
        })
    }

    /// Bytes of KV cache one token takes (f32 keys and values of every layer).
    pub fn kv_bytes_per_token(&self) -> usize {
        let c = self.thinker.text.config();
        2 * c.num_hidden_layers * c.num_key_value_heads * c.head_dim() * 4
    }

    /// One step of the engine in one decoder forward: a token for each sequence of `seqs` (all
    /// prefilled), sampled from its logits and fed, for every sequence that goes on, and the next
    /// chunk of `prefill`'s prompt beside them: `chunk_tokens` of it (at least one; within
    /// [`STEP_ROWS`] rows in all), or [`PREFILL_CHUNK_TOKENS`] when nothing decodes. A new request
    /// so costs the running streams a step a little longer, not a pass of its own over the
    /// weights.
    /// Leaves each fed sequence's next logits, and the prefilled one's once its prompt is cached.
    /// A sequence's own failure (its text cannot be decoded, or its rows cannot be run) is its
    /// result: when the batched forward fails or panics, the caches are put back and each
    /// sequence's rows run alone, so only the ones that fail alone fail (with `model::gemm` a
    /// row's result is the one it gets alone, so the others' tokens are the same either way).
    pub fn step(
        &self,
        seqs: &mut [&mut Sequence],
        prefill: Option<&mut Sequence>,
        chunk_tokens: usize,
    ) -> Result<StepOutcome, PipelineError> {
        let t = Instant::now();
        let (mut tokens, fed) = self.sample_next(seqs);
        let mut prefill = prefill.filter(|p| !p.is_prefilled());
        let chunk = prefill.as_ref().map(|p| {
            let room = if fed.is_empty() {
                PREFILL_CHUNK_TOKENS
            } else {
                chunk_tokens.min(STEP_ROWS.saturating_sub(fed.len())).max(1)
            };
            (p.prefilled, (p.prefilled + room).min(p.prompt_ids.len()))
        });
        let mut chunk = prefill
            .as_deref_mut()
            .zip(chunk)
            .map(|(p, (start, end))| (p, start, end));
        let parts = fed.len() + usize::from(chunk.is_some());
        if parts == 0 {
            return Ok(StepOutcome {
                tokens,
                prefill_done: None,
            });
        }
        let batched = self.forward_step(
            seqs,
            &fed,
            chunk
                .as_mut()
                .map(|(p, start, end)| (&mut **p, *start, *end)),
        );
        let prefill_done = match (batched, fed.first()) {
            (Ok(done), _) => chunk.is_some().then_some(Ok(done)),
            (Err(e), Some(&(i, _))) if parts == 1 => {
                tokens[i] = Err(e);
                None
            }
            (Err(e), None) => Some(Err(e)),
            (Err(e), _) => {
                tracing::warn!(error = %e, sequences = parts, "a batched decoder step failed; its sequences run alone");
                for &(i, token) in &fed {
                    if let Err(alone) = self.forward_step(seqs, &[(i, token)], None) {
                        tokens[i] = Err(alone);
                    }
                }
                chunk.map(|chunk| self.forward_step(seqs, &[], Some(chunk)))
            }
        };
        if let Some(p) = prefill.filter(|_| prefill_done.is_some()) {
            // The whole step counts: the chunk's share of it is what it cost the others too.
            p.timings.prefill_ms += t.elapsed().as_secs_f64() * 1e3;
        }
        Ok(StepOutcome {
            tokens,
            prefill_done,
        })
    }

    /// One forward over `fed`'s tokens and rows `start..end` of `chunk`'s prompt: the fed
    /// sequences' next logits, the chunk's progress (and its logits and prefix-cache entry when it
    /// ends the prompt); whether the chunk ended it. A panic is this forward's error, and a failed
    /// forward leaves every cache it touched at its length before (the layers' appends are only
    /// committed after the last one; the truncation also covers a failure after the commit).
    fn forward_step(
        &self,
        seqs: &mut [&mut Sequence],
        fed: &[(usize, u32)],
        mut chunk: Option<(&mut Sequence, usize, usize)>,
    ) -> Result<bool, PipelineError> {
        let cached: Vec<usize> = fed.iter().map(|&(i, _)| seqs[i].cache.seq_len()).collect();
        let chunk_cached = chunk.as_ref().map(|(p, _, _)| p.cache.seq_len());
        let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let Some((p, start, end)) = chunk.as_mut() else {
                let logits = self.forward_rows(seqs, fed, None)?;
                self.hand_out(seqs, fed, &logits)?;
                return Ok(false);
            };
            let done = *end == p.prompt_ids.len();
            let logits = self.forward_rows(seqs, fed, Some((&mut **p, *start, *end, done)))?;
            self.hand_out(seqs, fed, &logits)?;
            if done {
                p.logits = Some(logits.get(fed.len())?.to_vec1()?);
                self.prefix_cache.insert(&p.cache, &p.cuts);
            }
            p.prefilled = *end;
            Ok(done)
        }));
        let result = run.unwrap_or_else(|payload| {
            let message = crate::panics::payload_message(&*payload);
            tracing::error!(panic = %message, "a decoder forward panicked; contained");
            Err(PipelineError::ServerFault(format!(
                "the decoder step panicked: {message}"
            )))
        });
        if result.is_err() {
            for (&(i, _), &len) in fed.iter().zip(&cached) {
                seqs[i].cache.truncate(len);
            }
            if let (Some((p, _, _)), Some(len)) = (chunk, chunk_cached) {
                p.cache.truncate(len);
            }
        }
        result
    }

    /// Each sequence's next token, sampled from its logits: its step, and (index, token) of those
    /// that go on (to be fed).
    fn sample_next(&self, seqs: &mut [&mut Sequence]) -> (Vec<TokenResult>, Vec<(usize, u32)>) {
        let mut tokens = Vec::with_capacity(seqs.len());
        let mut fed = Vec::new();
        for (i, seq) in seqs.iter_mut().enumerate() {
            let Some(mut logits) = seq.logits.take() else {
                tokens.push(Err(PipelineError::InvalidRequest(
                    "a sequence was stepped before its prefill finished".into(),
                )));
                continue;
            };
            if seq.decode.is_exhausted() {
                tokens.push(Ok(SequenceStep {
                    delta: String::new(),
                    finish: Some(FinishReason::Length),
                }));
                continue;
            }
            match seq.decode.advance(self, &mut logits) {
                Ok(step) => {
                    if step.finish.is_none() {
                        fed.push((i, step.token));
                    }
                    tokens.push(Ok(SequenceStep {
                        delta: step.delta,
                        finish: step.finish,
                    }));
                }
                Err(e) => tokens.push(Err(e)),
            }
        }
        (tokens, fed)
    }

    /// The step's decoder forward: one row per fed token, then rows `start..end` of `chunk`'s
    /// prompt. Returns the logits `[n, vocab]` of the fed rows, then of the chunk's last row when
    /// it ends the prompt (`done`); no rows when neither is wanted.
    fn forward_rows(
        &self,
        seqs: &mut [&mut Sequence],
        fed: &[(usize, u32)],
        chunk: Option<(&mut Sequence, usize, usize, bool)>,
    ) -> Result<Tensor, PipelineError> {
        let ids: Vec<u32> = fed.iter().map(|&(_, t)| t).collect();
        let mut positions = batch_positions(seqs, fed);
        let mut lens = vec![1; fed.len()];
        let mut parts = Vec::with_capacity(2);
        if !ids.is_empty() {
            parts.push(self.thinker.text.embed(&ids)?.to_dtype(DType::F32)?);
        }
        let mut caches: Vec<&mut KvCache> = Vec::with_capacity(fed.len() + 1);
        let mut wanted = fed.iter().map(|&(i, _)| i).peekable();
        for (i, seq) in seqs.iter_mut().enumerate() {
            if wanted.peek() == Some(&i) {
                wanted.next();
                caches.push(&mut seq.cache);
            }
        }
        let mut last_row = false;
        if let Some((p, start, end, done)) = chunk {
            let rows = p.embeds.narrow(1, start, end - start)?;
            parts.push(rows.to_dtype(DType::F32)?);
            positions.extend(&p.positions.slice(start, end));
            lens.push(end - start);
            caches.push(&mut p.cache);
            last_row = done;
        }
        let embeds = Tensor::cat(&parts, 1)?;
        let hidden = self
            .thinker
            .text
            .forward_segments(&embeds, &positions, &mut caches, &lens)?
            .squeeze(0)?;
        let mut rows: Vec<u32> = (0..fed.len() as u32).collect();
        if last_row {
            rows.push(hidden.dim(0)? as u32 - 1);
        }
        if rows.is_empty() {
            // A chunk in mid-prompt alone: no logits wanted (none is ever read from this).
            return Ok(hidden.narrow(0, 0, 0)?);
        }
        let index = Tensor::new(rows.as_slice(), hidden.device())?;
        Ok(self.thinker.text.logits(&hidden.index_select(&index, 0)?)?)
    }

    /// Row r of `logits` to the r-th fed sequence, for its next token.
    fn hand_out(
        &self,
        seqs: &mut [&mut Sequence],
        fed: &[(usize, u32)],
        logits: &Tensor,
    ) -> Result<(), PipelineError> {
        for (row, &(i, _)) in fed.iter().enumerate() {
            seqs[i].logits = Some(logits.get(row)?.to_vec1()?);
        }
        Ok(())
    }

    /// The output of a finished (or stopped) sequence.
    pub fn finish_sequence(
        &self,
        seq: Sequence,
        finish_reason: FinishReason,
    ) -> Result<SequenceOutput, PipelineError> {
        let prompt_tokens = seq.prompt_ids.len();
        let (generation, tail) =
            seq.decode
                .finish(self, prompt_tokens, finish_reason, seq.start, seq.timings)?;
        let PlanOutput { generation, plan } = self.finish_request(generation, &seq.finish)?;
        Ok(SequenceOutput {
            generation,
            plan,
            tail,
        })
    }
}

/// The position of each fed token: its sequence's cached length plus its rope delta, on all three
/// axes (`compute_3d_position_ids` during decoding).
fn batch_positions(seqs: &[&mut Sequence], fed: &[(usize, u32)]) -> Positions3 {
    let p: Vec<i64> = fed
        .iter()
        .map(|&(i, _)| seqs[i].cache.seq_len() as i64 + seqs[i].rope_delta)
        .collect();
    Positions3 {
        t: p.clone(),
        h: p.clone(),
        w: p,
    }
}
