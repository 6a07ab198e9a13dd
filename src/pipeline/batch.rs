//! Continuous batching on the pipeline's side: a prepared request ([`PreparedRequest`]: media,
//! placeholders, TMRoPE already done off this thread) becomes a [`Sequence`] — its prompt through the
//! encoders and its own KV cache — that the engine prefills a chunk at a time and then decodes one
//! token per step together with every other running sequence, in one batched decoder forward
//! ([`Pipeline::decode_step`]).

use std::time::Instant;

use candle_core::Tensor;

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
        let constrain = options.constrain_cot.unwrap_or(self.is_demo());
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

    /// Prefills the next chunk of `seq`'s prompt ([`PREFILL_CHUNK_TOKENS`]); whether it is done.
    pub fn prefill_step(&self, seq: &mut Sequence) -> Result<bool, PipelineError> {
        let l = seq.prompt_ids.len();
        if seq.prefilled >= l {
            return Ok(true);
        }
        let t = Instant::now();
        let start = seq.prefilled;
        let end = (start + PREFILL_CHUNK_TOKENS).min(l);
        let hidden = self.thinker.text.forward(
            &seq.embeds.narrow(1, start, end - start)?,
            &seq.positions.slice(start, end),
            &mut seq.cache,
        )?;
        seq.prefilled = end;
        if end == l {
            seq.logits = Some(self.thinker.last_logits(&hidden)?);
            self.prefix_cache.insert(&seq.cache, &seq.cuts);
        }
        seq.timings.prefill_ms += t.elapsed().as_secs_f64() * 1e3;
        Ok(end == l)
    }

    /// One token for each prefilled sequence: sampled from its logits, then fed, for every sequence
    /// that goes on, through one batched decoder forward that leaves its next logits. A sequence's
    /// own failure (its text cannot be decoded) is its result; a failed forward fails the step.
    pub fn decode_step(
        &self,
        seqs: &mut [&mut Sequence],
    ) -> Result<Vec<Result<SequenceStep, PipelineError>>, PipelineError> {
        let mut results = Vec::with_capacity(seqs.len());
        let mut fed = Vec::new();
        for (i, seq) in seqs.iter_mut().enumerate() {
            let Some(mut logits) = seq.logits.take() else {
                results.push(Err(PipelineError::InvalidRequest(
                    "a sequence was stepped before its prefill finished".into(),
                )));
                continue;
            };
            if seq.decode.is_exhausted() {
                results.push(Ok(SequenceStep {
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
                    results.push(Ok(SequenceStep {
                        delta: step.delta,
                        finish: step.finish,
                    }));
                }
                Err(e) => results.push(Err(e)),
            }
        }
        if fed.is_empty() {
            return Ok(results);
        }
        let tokens: Vec<u32> = fed.iter().map(|&(_, t)| t).collect();
        let positions = batch_positions(seqs, &fed);
        let embeds = self.thinker.text.embed(&tokens)?;
        let mut caches: Vec<&mut KvCache> = Vec::with_capacity(fed.len());
        let mut wanted = fed.iter().map(|&(i, _)| i).peekable();
        for (i, seq) in seqs.iter_mut().enumerate() {
            if wanted.peek() == Some(&i) {
                wanted.next();
                caches.push(&mut seq.cache);
            }
        }
        let hidden = self
            .thinker
            .text
            .forward_batch(&embeds, &positions, &mut caches)?;
        let logits = self.thinker.text.logits(&hidden.squeeze(0)?)?;
        for (row, &(i, _)) in fed.iter().enumerate() {
            seqs[i].logits = Some(logits.get(row)?.to_vec1()?);
        }
        Ok(results)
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
