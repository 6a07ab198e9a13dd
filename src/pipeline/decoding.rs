//! One generation's state after its prefill — sampling, the CoT grammar, streaming detokenisation,
//! the output's bookkeeping — stepped a token at a time, by [`Pipeline::decode`] (one sequence) and by
//! the engine's batched steps alike, so both follow the same rules.

use std::time::Instant;

use crate::generate::constraint::GrammarPosition;
use crate::generate::stream::TextStreamer;
use crate::generate::{FinishReason, Generation, Sampler, StopConfig, TokenConstraint, Usage};

use super::{GenerateOptions, GenerateOutput, Pipeline, PipelineError, Timings};

/// A generated token and what it added to the text.
#[derive(Debug, Clone, PartialEq)]
pub struct Advanced {
    pub token: u32,
    /// New text; empty for an end-of-sequence id or a byte of an unfinished UTF-8 character.
    pub delta: String,
    /// Set when this token ends the generation.
    pub finish: Option<FinishReason>,
}

pub(crate) struct DecodeState {
    generation: Generation,
    sampler: Sampler,
    /// Where the constrained walk stands; `None` when unconstrained.
    grammar: Option<GrammarPosition>,
    streamer: TextStreamer,
    text: String,
    first_token_at: Option<Instant>,
}

impl DecodeState {
    pub fn new(
        p: &Pipeline,
        prompt_ids: &[u32],
        opts: &GenerateOptions,
        constrain_cot: bool,
    ) -> Result<Self, PipelineError> {
        opts.sampling
            .validate()
            .map_err(PipelineError::InvalidRequest)?;
        let grammar = if constrain_cot {
            Some(p.cot_grammar()?.start().position())
        } else {
            None
        };
        let stop = StopConfig {
            max_new_tokens: opts.max_new_tokens,
            eos_token_ids: p.eos_token_ids.clone(),
            ignore_eos: opts.ignore_eos,
        };
        Ok(Self {
            generation: Generation::new(prompt_ids, stop),
            sampler: Sampler::new(opts.sampling.clone()),
            grammar,
            streamer: TextStreamer::new(),
            text: String::new(),
            first_token_at: None,
        })
    }

    /// Whether the generation may not produce a single token.
    pub fn is_exhausted(&self) -> bool {
        self.generation.is_exhausted()
    }

    /// Samples the next token from `logits` and decodes its text.
    pub fn advance(&mut self, p: &Pipeline, logits: &mut [f32]) -> Result<Advanced, PipelineError> {
        let (token, finish) = match self.grammar {
            Some(position) => {
                let mut walk = p.cot_grammar()?.resume(position);
                let next = self.generation.next_token(
                    logits,
                    &mut self.sampler,
                    Some(&mut walk as &mut dyn TokenConstraint),
                );
                self.grammar = Some(walk.position());
                next
            }
            None => self.generation.next_token(logits, &mut self.sampler, None),
        };
        self.record(p, token, finish)
    }

    /// Whether the next tokens may be chosen by the decoder itself ([`Advanced`] via
    /// [`DecodeState::advance_chosen`]): plain greedy and unconstrained.
    pub fn is_plain_greedy(&self) -> bool {
        self.grammar.is_none() && self.sampler.params().is_plain_greedy()
    }

    /// Takes a token the decoder chose (see [`DecodeState::is_plain_greedy`]) and decodes its text.
    pub fn advance_chosen(&mut self, p: &Pipeline, token: u32) -> Result<Advanced, PipelineError> {
        let (token, finish) = self.generation.push(token);
        self.record(p, token, finish)
    }

    fn record(
        &mut self,
        p: &Pipeline,
        token: u32,
        finish: Option<FinishReason>,
    ) -> Result<Advanced, PipelineError> {
        self.first_token_at.get_or_insert_with(Instant::now);
        let delta = if p.eos_token_ids.contains(&token) {
            String::new()
        } else {
            self.streamer.push(p.tokenizer(), token)?
        };
        self.text.push_str(&delta);
        Ok(Advanced {
            token,
            delta,
            finish,
        })
    }

    pub fn generated_ids(&self) -> &[u32] {
        self.generation.ids()
    }

    /// The output, and the text still held by the streamer (to be sent as a last delta).
    pub fn finish(
        mut self,
        p: &Pipeline,
        prompt_tokens: usize,
        finish_reason: FinishReason,
        start: Instant,
        mut timings: Timings,
    ) -> Result<(GenerateOutput, String), PipelineError> {
        let tail = self.streamer.flush(p.tokenizer())?;
        self.text.push_str(&tail);
        let ids = self.generation.into_ids();
        let n = ids.len();
        timings.ttft_ms = self
            .first_token_at
            .map(|t| (t - start).as_secs_f64() * 1e3)
            .unwrap_or(0.0);
        // From the first token on: a sequence of the batching engine is made before its prefill
        // chunks run, so the time since it was made would count the prefill as decoding.
        let decode_s = self
            .first_token_at
            .map_or(0.0, |t| t.elapsed().as_secs_f64());
        timings.decode_tokens_per_s = if n > 1 && decode_s > 0.0 {
            (n - 1) as f64 / decode_s
        } else {
            0.0
        };
        timings.total_ms = start.elapsed().as_secs_f64() * 1e3;
        Ok((
            GenerateOutput {
                text: self.text,
                finish_reason,
                usage: Usage::new(prompt_tokens, n),
                timings,
                generated_ids: ids,
            },
            tail,
        ))
    }
}
