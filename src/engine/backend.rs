//! What the worker thread drives: one model, called from one thread. A batching backend can later
//! grow a `run_batch` beside `run` without changing the engine's interface to front ends.

use std::ops::ControlFlow;

use super::task::{Completion, Task};
use crate::pipeline::session::{SessionJob, StepReport};
use crate::pipeline::{PipelineError, RequestLimits};

pub trait Backend: Send + 'static {
    /// The model id clients see (`/v1/models`, the `model` field of responses).
    fn model_name(&self) -> String;

    /// Takes the server's limits (what the pipeline accepts), once, after loading.
    fn apply_limits(&mut self, limits: &RequestLimits) {
        let _ = limits;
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
