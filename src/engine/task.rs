//! What goes into the engine (a [`Task`] with its deadline) and what comes back (a stream of
//! [`Event`]s ending in one `Done`).

use std::time::Instant;

use tokio::sync::mpsc;

use super::cancel::{CancelReason, CancelToken};
use super::error::EngineError;
use crate::pipeline::request::{Conversation, PlanRequest, RequestOptions};
use crate::pipeline::session::{SessionJob, StepReport};
use crate::pipeline::{GenerateOutput, PreparedRequest};
use crate::plan::ego::EgoState;
use crate::plan::Plan;

/// One unit of model work. A backend with a [`Preprocessor`](crate::pipeline::Preprocessor)
/// receives chat and plan requests as [`Task::Prepared`], their host work done in the server's
/// validation stage; `Chat` and `Plan` are those requests as validated, for backends without one.
#[derive(Debug, Clone)]
pub enum Task {
    /// A chat or driving request whose prompt is prepared (media preprocessed, tokenized, positions
    /// computed): the worker only runs the model on it.
    Prepared(Box<PreparedRequest>),
    /// A free-form conversation (OpenAI chat); the text is still parsed as a plan.
    Chat {
        conversation: Conversation,
        options: RequestOptions,
        /// The `ego` extension: already rendered into the conversation; the plan's check starts
        /// from it.
        ego: Option<EgoState>,
    },
    /// A driving request: camera, spoken command, optional text.
    Plan(Box<PlanRequest>),
    /// One step of a streaming driving session (the WebSocket route); ends in `StepDone`.
    Session(SessionJob),
}

/// A finished generation and the plan parsed from its text.
#[derive(Debug, Clone)]
pub struct Completion {
    pub generation: GenerateOutput,
    pub plan: Plan,
}

/// What a caller receives, in order: zero or more `Token`s, then exactly one `Done`.
#[derive(Debug)]
pub enum Event {
    /// The job left the queue and the model started on it.
    Started,
    /// A text delta.
    Token(String),
    /// Boxed: a completion is large next to a token.
    Done(Box<Result<Completion, EngineError>>),
    /// The end of a [`Task::Session`] step (instead of `Done`).
    StepDone(Result<StepReport, EngineError>),
}

/// A task as submitted.
#[derive(Debug)]
pub struct Submission {
    /// Request id, for logs.
    pub id: String,
    pub task: Task,
    /// Work still running (or queued) at this instant is cancelled.
    pub deadline: Option<Instant>,
}

/// A job in the queue or on the worker.
#[derive(Debug)]
pub(crate) struct Job {
    pub id: String,
    pub task: Task,
    pub deadline: Option<Instant>,
    pub cancel: CancelToken,
    pub events: mpsc::UnboundedSender<Event>,
    pub submitted_at: Instant,
}

impl Job {
    /// Why this job should stop now, if it should.
    pub fn stop_reason(&self, now: Instant) -> Option<CancelReason> {
        if let Some(reason) = self.cancel.reason() {
            return Some(reason);
        }
        if self.deadline.is_some_and(|d| now >= d) {
            self.cancel.cancel(CancelReason::Deadline);
            return self.cancel.reason();
        }
        if self.events.is_closed() {
            self.cancel.cancel(CancelReason::ClientGone);
            return self.cancel.reason();
        }
        None
    }
}

/// The caller's side of a submitted job. Dropping it cancels the job (the worker notices the closed
/// channel at its next token). The deadline is enforced here too, so that a job still waiting in the
/// queue (or in a long prefill) answers on time.
#[derive(Debug)]
pub struct JobHandle {
    pub id: String,
    events: mpsc::UnboundedReceiver<Event>,
    cancel: CancelToken,
    deadline: Option<Instant>,
    finished: bool,
}

impl JobHandle {
    pub(crate) fn new(
        id: String,
        events: mpsc::UnboundedReceiver<Event>,
        cancel: CancelToken,
        deadline: Option<Instant>,
    ) -> Self {
        Self {
            id,
            events,
            cancel,
            deadline,
            finished: false,
        }
    }

    /// The next event; `None` after `Done` (or `StepDone`).
    pub async fn next(&mut self) -> Option<Event> {
        if self.finished {
            return None;
        }
        let received = match self.deadline {
            Some(deadline) => tokio::time::timeout_at(deadline.into(), self.events.recv()).await,
            None => Ok(self.events.recv().await),
        };
        let event = match received {
            Ok(Some(event)) => event,
            // The worker dropped the job without a `Done`: only possible if the worker thread died.
            Ok(None) => Event::Done(Box::new(Err(EngineError::WorkerGone))),
            Err(_elapsed) => {
                // The worker sees the reason when it reaches the job, and records it.
                self.cancel.cancel(CancelReason::Deadline);
                Event::Done(Box::new(Err(EngineError::DeadlineExceeded)))
            }
        };
        if matches!(event, Event::Done(_) | Event::StepDone(_)) {
            self.finished = true;
        }
        Some(event)
    }

    /// Waits for the result, discarding the token stream.
    pub async fn finish(mut self) -> Result<Completion, EngineError> {
        while let Some(event) = self.next().await {
            if let Event::Done(result) = event {
                return *result;
            }
        }
        Err(EngineError::WorkerGone)
    }

    /// A token that cancels this job from elsewhere (a session's newer command).
    pub fn cancel_token(&self) -> CancelToken {
        self.cancel.clone()
    }

    pub fn cancel(&self) {
        self.cancel.cancel(CancelReason::Requested);
    }
}
