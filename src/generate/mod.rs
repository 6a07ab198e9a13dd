//! Generation: the decode loop over any [`Decoder`], sampling, stopping, streaming, usage.

pub mod constraint;
pub mod sampling;
pub mod stream;

use std::ops::ControlFlow;

use serde::Serialize;

pub use sampling::{Sampler, SamplingParams};

/// One decoding step: feed the chosen token, get the logits for the next one.
pub trait Decoder {
    type Error;
    fn step(&mut self, token: u32) -> Result<Vec<f32>, Self::Error>;

    /// Feeds `token` and returns the greedy choice of the next one (the first of the highest
    /// logits). A GPU decoder overrides it to take the argmax on the device and copy one id back
    /// instead of the whole vocabulary row.
    fn step_greedy(&mut self, token: u32) -> Result<u32, Self::Error> {
        Ok(sampling::argmax(&self.step(token)?))
    }
}

/// Restricts the tokens allowed at each step (constrained decoding).
pub trait TokenConstraint {
    /// `None`: anything goes; otherwise a mask over the vocabulary.
    fn allowed(&mut self, vocab_size: usize) -> Option<Vec<bool>>;
    /// Records the chosen token.
    fn advance(&mut self, token: u32);
    /// Whether the constraint is satisfied and generation may stop here.
    fn is_complete(&self) -> bool;
}

#[derive(Debug, Clone, PartialEq)]
pub struct StopConfig {
    pub max_new_tokens: usize,
    pub eos_token_ids: Vec<u32>,
    /// Run exactly `max_new_tokens` steps.
    pub ignore_eos: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FinishReason {
    /// An end-of-sequence token was produced.
    Stop,
    /// `max_new_tokens` reached.
    Length,
    /// The caller stopped it (client gone, newer command, deadline).
    Cancelled,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
pub struct Usage {
    pub prompt_tokens: usize,
    pub completion_tokens: usize,
    pub total_tokens: usize,
}

impl Usage {
    pub fn new(prompt_tokens: usize, completion_tokens: usize) -> Self {
        Self {
            prompt_tokens,
            completion_tokens,
            total_tokens: prompt_tokens + completion_tokens,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Generated {
    /// Generated ids, the eos token included when it ended the run.
    pub ids: Vec<u32>,
    pub finish_reason: FinishReason,
}

/// One generation, a token at a time: the prompt and generated ids (for the repetition penalty) and
/// the stop rules. Both [`generate`] and the engine's batched decoding step it.
#[derive(Debug, Clone)]
pub struct Generation {
    context: Vec<u32>,
    ids: Vec<u32>,
    stop: StopConfig,
}

impl Generation {
    pub fn new(prompt_ids: &[u32], stop: StopConfig) -> Self {
        Self {
            context: prompt_ids.to_vec(),
            ids: Vec::new(),
            stop,
        }
    }

    /// The ids generated so far.
    pub fn ids(&self) -> &[u32] {
        &self.ids
    }

    pub fn into_ids(self) -> Vec<u32> {
        self.ids
    }

    /// Whether nothing may be generated at all (`max_new_tokens` 0).
    pub fn is_exhausted(&self) -> bool {
        self.ids.len() >= self.stop.max_new_tokens
    }

    /// Samples the next token from `logits`; returns it and, when it ends the generation, why
    /// (an end-of-sequence id not ignored, or `max_new_tokens` reached).
    pub fn next_token(
        &mut self,
        logits: &mut [f32],
        sampler: &mut Sampler,
        constraint: Option<&mut dyn TokenConstraint>,
    ) -> (u32, Option<FinishReason>) {
        let vocab = logits.len();
        let token = match constraint {
            Some(c) => {
                let mask = c.allowed(vocab);
                let token = sampler.sample(logits, &self.context, mask.as_deref());
                c.advance(token);
                token
            }
            None => sampler.sample(logits, &self.context, None),
        };
        self.push(token)
    }

    /// Records a token chosen elsewhere ([`Decoder::step_greedy`]); as [`Generation::next_token`]
    /// returns it, with why it ends the generation, if it does.
    pub fn push(&mut self, token: u32) -> (u32, Option<FinishReason>) {
        self.ids.push(token);
        self.context.push(token);
        let finish = if self.stop.eos_token_ids.contains(&token) && !self.stop.ignore_eos {
            Some(FinishReason::Stop)
        } else if self.ids.len() >= self.stop.max_new_tokens {
            Some(FinishReason::Length)
        } else {
            None
        };
        (token, finish)
    }
}

/// Runs the decode loop from the prompt's last logits. `on_token` sees each id as it is chosen and
/// may break to cancel.
pub fn generate<D: Decoder>(
    first_logits: Vec<f32>,
    decoder: &mut D,
    prompt_ids: &[u32],
    stop: &StopConfig,
    sampler: &mut Sampler,
    mut constraint: Option<&mut dyn TokenConstraint>,
    mut on_token: impl FnMut(u32) -> ControlFlow<()>,
) -> Result<Generated, D::Error> {
    let mut generation = Generation::new(prompt_ids, stop.clone());
    let mut logits = first_logits;
    if generation.is_exhausted() {
        return Ok(Generated {
            ids: Vec::new(),
            finish_reason: FinishReason::Length,
        });
    }
    loop {
        let (token, finish) = generation.next_token(
            &mut logits,
            sampler,
            constraint
                .as_mut()
                .map(|c| &mut **c as &mut dyn TokenConstraint),
        );
        if on_token(token).is_break() {
            return Ok(Generated {
                ids: generation.into_ids(),
                finish_reason: FinishReason::Cancelled,
            });
        }
        if let Some(finish_reason) = finish {
            return Ok(Generated {
                ids: generation.into_ids(),
                finish_reason,
            });
        }
        logits = decoder.step(token)?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Logits that always favour `(last + 1) % vocab`.
    struct Counter {
        vocab: usize,
        steps: usize,
    }

    impl Decoder for Counter {
        type Error = ();
        fn step(&mut self, token: u32) -> Result<Vec<f32>, ()> {
            self.steps += 1;
            let mut l = vec![0.0; self.vocab];
            l[(token as usize + 1) % self.vocab] = 1.0;
            Ok(l)
        }
    }

    fn first(vocab: usize) -> Vec<f32> {
        let mut l = vec![0.0; vocab];
        l[0] = 1.0;
        l
    }

    #[test]
    fn stops_on_eos_unless_ignored() {
        let stop = StopConfig {
            max_new_tokens: 10,
            eos_token_ids: vec![2],
            ignore_eos: false,
        };
        let mut d = Counter { vocab: 5, steps: 0 };
        let g = generate(
            first(5),
            &mut d,
            &[],
            &stop,
            &mut Sampler::new(SamplingParams::greedy()),
            None,
            |_| ControlFlow::Continue(()),
        )
        .unwrap();
        assert_eq!(g.ids, vec![0, 1, 2]);
        assert_eq!(g.finish_reason, FinishReason::Stop);
        let stop = StopConfig {
            ignore_eos: true,
            ..stop
        };
        let mut d = Counter { vocab: 5, steps: 0 };
        let g = generate(
            first(5),
            &mut d,
            &[],
            &stop,
            &mut Sampler::new(SamplingParams::greedy()),
            None,
            |_| ControlFlow::Continue(()),
        )
        .unwrap();
        assert_eq!(g.ids.len(), 10);
        assert_eq!(g.finish_reason, FinishReason::Length);
        // No decoder step is wasted after the last token.
        assert_eq!(d.steps, 9);
    }

    #[test]
    fn step_greedy_is_the_first_argmax_of_step_and_push_keeps_the_stop_rules() {
        let mut d = Counter { vocab: 5, steps: 0 };
        assert_eq!(d.step_greedy(3).unwrap(), 4);
        assert_eq!(d.step_greedy(4).unwrap(), 0);
        let mut g = Generation::new(
            &[1],
            StopConfig {
                max_new_tokens: 2,
                eos_token_ids: vec![7],
                ignore_eos: false,
            },
        );
        assert_eq!(g.push(3), (3, None));
        assert_eq!(g.push(7), (7, Some(FinishReason::Stop)));
        assert_eq!(g.ids(), &[3, 7]);
    }

    #[test]
    fn callback_cancels() {
        let stop = StopConfig {
            max_new_tokens: 10,
            eos_token_ids: vec![],
            ignore_eos: false,
        };
        let mut d = Counter { vocab: 5, steps: 0 };
        let g = generate(
            first(5),
            &mut d,
            &[],
            &stop,
            &mut Sampler::new(SamplingParams::greedy()),
            None,
            |t| {
                if t == 3 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            },
        )
        .unwrap();
        assert_eq!(g.ids, vec![0, 1, 2, 3]);
        assert_eq!(g.finish_reason, FinishReason::Cancelled);
    }
}
