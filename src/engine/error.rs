//! Engine errors: admission refusals, cancellations and the backend's own failures.

use super::cancel::CancelReason;
use crate::pipeline::PipelineError;

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error("the queue is full ({capacity} requests waiting); retry in about {retry_after_s} s")]
    QueueFull { capacity: usize, retry_after_s: u64 },
    #[error("the model is still loading")]
    Loading,
    #[error("the model failed to load: {0}")]
    LoadFailed(String),
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error("the request was cancelled ({0})")]
    Cancelled(CancelReason),
    #[error("the request's deadline passed before it finished")]
    DeadlineExceeded,
    #[error(transparent)]
    Backend(Box<PipelineError>),
    #[error("the request crashed the model worker (contained): {0}")]
    Panicked(String),
    #[error("the model worker stopped")]
    WorkerGone,
}

impl From<PipelineError> for EngineError {
    fn from(e: PipelineError) -> Self {
        EngineError::Backend(Box::new(e))
    }
}

impl EngineError {
    /// Whether the request itself was at fault.
    pub fn is_client_error(&self) -> bool {
        match self {
            EngineError::Backend(e) => e.is_client_error(),
            _ => false,
        }
    }
}
