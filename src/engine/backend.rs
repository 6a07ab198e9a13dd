//! What the worker thread drives: one model, called from one thread. A backend that can batch hands
//! the scheduler a [`Batcher`]: requests then become sequences that are prefilled a chunk at a time
//! and decoded together, one batched forward per step; the others run a task whole through `run`.

use std::ops::ControlFlow;

use super::task::{Completion, Task};
use crate::generate::FinishReason;
use std::sync::Arc;

use crate::pipeline::session::{SessionJob, StepReport};
use crate::pipeline::{PipelineError, Preprocessor, RequestLimits};

pub trait Backend: Send + 'static {
    /// The model id clients see (`/v1/models`, the `model` field of responses).
    fn model_name(&self) -> String;

    /// Continuous batching, where the backend supports it (`None`: every task runs through `run`).
    fn batcher(&mut self) -> Option<&mut dyn Batcher> {
        None
    }

    /// The prefix cache's counters, where the backend has one (for `/metrics`).
    fn prefix_cache_stats(&self) -> Option<crate::pipeline::prefix_cache::PrefixCacheStats> {
        None
    }

    /// Takes the server's limits (what the pipeline accepts), once, after loading.
    fn apply_limits(&mut self, limits: &RequestLimits) {
        let _ = limits;
    }

    /// What prepares this backend's prompts, published to the server once loaded (after
    /// [`Backend::apply_limits`]): the server then submits chat and plan requests as
    /// [`Task::Prepared`]. `None`: it takes them as validated.
    fn preprocessor(&self) -> Option<Arc<Preprocessor>> {
        None
    }

    /// Runs one task. `on_text` receives text deltas as they are decoded, and an empty delta
    /// ([`crate::pipeline::POLL`]) between prefill chunks and for tokens without text; returning
    /// `Break` stops generation (the result then has `finish_reason` `Cancelled`).
    fn run(
        &mut self,
        task: &Task,
        on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
    ) -> Result<Completion, PipelineError>;

    /// Runs one step of a streaming session; only a command's end generates (through `on_text`).
    fn session(
        &mut self,
        job: &SessionJob,
        on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
    ) -> Result<StepReport, PipelineError> {
        let _ = (job, on_text);
        Err(PipelineError::ServerFault(
            "this model backend has no streaming sessions".into(),
        ))
    }
}

/// A running sequence, as the scheduler names it.
pub type SequenceId = u64;

/// One token of a batched step, for one sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct StepToken {
    /// New text; empty when the token added none yet (still a moment to check cancellation).
    pub delta: String,
    /// Set when the sequence is done.
    pub finish: Option<FinishReason>,
}

/// What a step did: a token per decoded sequence (in the order asked), and for the prefilled
/// sequence whether its prompt is all cached now.
#[derive(Debug)]
pub struct StepResult {
    pub tokens: Vec<Result<StepToken, PipelineError>>,
    pub prefilled: Option<Result<bool, PipelineError>>,
}

/// The sequences a batching backend holds for the scheduler, by id.
pub trait Batcher: Send {
    /// Starts a prepared task as a sequence (its media through the encoders; no decoder work yet).
    fn start(&mut self, id: SequenceId, task: &Task) -> Result<(), PipelineError>;

    /// KV-cache bytes the sequence may come to hold (its prompt and all its new tokens).
    fn kv_bytes(&self, id: SequenceId) -> usize;

    /// One step in one batched forward: a token for each of `decode` (all prefilled) and the next
    /// chunk of `prefill`'s prompt beside them (`chunk_tokens` of it while others decode). The
    /// outer error fails the whole step; an inner one only its sequence.
    fn step(
        &mut self,
        decode: &[SequenceId],
        prefill: Option<SequenceId>,
        chunk_tokens: usize,
    ) -> Result<StepResult, PipelineError>;

    /// Removes a sequence and returns its completion (with the text its streamer still held).
    fn finish(
        &mut self,
        id: SequenceId,
        reason: FinishReason,
    ) -> Result<(Completion, String), PipelineError>;

    /// Drops a sequence without a result (cancelled, failed).
    fn discard(&mut self, id: SequenceId);
}
