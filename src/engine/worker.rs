//! The model worker: one OS thread that owns the backend, takes jobs from the admission queue and
//! streams their tokens back. Model calls never run on tokio's threads, and a panic inside one job is
//! caught here, reported to that job's caller, and the thread goes on with the next.

use std::ops::ControlFlow;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;
use std::time::Instant;

use super::backend::Backend;
use super::cancel::CancelReason;
use super::error::EngineError;
use super::metrics::Outcome;
use super::task::{Completion, Event, Job, Task};
use super::EngineConfig;
use super::{EngineState, Shared};
use crate::generate::FinishReason;
use crate::panics::payload_message;
use crate::pipeline::session::StepReport;
use crate::pipeline::{GenerateOutput, Preprocessor};

/// Loads the model, then serves jobs until the queue is closed and drained.
pub(crate) fn run<B: Backend>(
    shared: Arc<Shared>,
    load: impl FnOnce() -> Result<B, String>,
    config: EngineConfig,
) {
    let mut backend = match catch_unwind(AssertUnwindSafe(load)) {
        Ok(Ok(backend)) => backend,
        Ok(Err(message)) => return shared.load_failed(message),
        Err(payload) => {
            return shared.load_failed(format!("panicked: {}", payload_message(&*payload)))
        }
    };
    if let Some(limits) = &config.request_limits {
        backend.apply_limits(limits);
    }
    shared.loaded(backend.model_name(), backend.preprocessor());
    if backend.batcher().is_some() {
        super::scheduler::run(&shared, &mut backend, &config);
    } else {
        while let Some(jobs) = shared.queue.pop_batch(1) {
            for job in jobs {
                run_job(&shared, &mut backend, job);
            }
        }
    }
    tracing::info!("model worker stopped");
}

/// Runs one job whole (sessions, and every job of a backend that does not batch).
pub(super) fn run_job<B: Backend>(shared: &Shared, backend: &mut B, job: Job) {
    let metrics = &shared.metrics;
    let started = Instant::now();
    metrics
        .queue_wait
        .record((started - job.submitted_at).as_secs_f64());
    let span = tracing::info_span!("job", request_id = %job.id);
    let _entered = span.enter();
    if let Some(reason) = job.stop_reason(started) {
        tracing::info!(%reason, "cancelled while queued");
        return finish(shared, &job, Err(cancelled(reason)), started);
    }
    shared.add_running(&job.cancel);
    metrics.in_flight.increment(1.0);
    let _ = job.events.send(Event::Started);
    let mut first_token = false;
    let mut on_text = |delta: &str| {
        let now = Instant::now();
        if job.stop_reason(now).is_some() {
            return ControlFlow::Break(());
        }
        if delta.is_empty() {
            // A poll (between prefill chunks, a token without text): `stop_reason` above saw
            // whether the caller is gone.
            return ControlFlow::Continue(());
        }
        if !first_token {
            first_token = true;
            metrics.ttft.record((now - job.submitted_at).as_secs_f64());
        }
        if job.events.send(Event::Token(delta.to_string())).is_err() {
            job.cancel.cancel(CancelReason::ClientGone);
            return ControlFlow::Break(());
        }
        ControlFlow::Continue(())
    };
    // On the compute pool (`threads::on_pool`): the model's parallel loops split by work stealing.
    let result = crate::threads::on_pool(|| {
        catch_unwind(AssertUnwindSafe(|| match &job.task {
            Task::Session(step) => backend.session(step, &mut on_text).map(Output::Step),
            task => backend
                .run(task, &mut on_text)
                .map(|c| Output::Completion(Box::new(c))),
        }))
    });
    metrics.in_flight.decrement(1.0);
    shared.remove_running(&job.cancel);
    let result = match result {
        Ok(Ok(output)) => match output.generation() {
            Some(generation) => {
                metrics
                    .generated_tokens
                    .increment(generation.usage.completion_tokens as u64);
                match (generation.finish_reason, job.stop_reason(Instant::now())) {
                    (FinishReason::Cancelled, reason) => {
                        Err(cancelled(reason.unwrap_or(CancelReason::Requested)))
                    }
                    _ => Ok(output),
                }
            }
            None => Ok(output),
        },
        Ok(Err(e)) => Err(EngineError::from(e)),
        Err(payload) => {
            let message = payload_message(&*payload);
            tracing::error!(panic = %message, "a request panicked in the model worker; contained");
            Err(EngineError::Panicked(message))
        }
    };
    finish(shared, &job, result, started);
}

pub(super) fn cancelled(reason: CancelReason) -> EngineError {
    match reason {
        CancelReason::Deadline => EngineError::DeadlineExceeded,
        other => EngineError::Cancelled(other),
    }
}

/// What a job produced: a request's completion, or a session step's report.
pub(super) enum Output {
    Completion(Box<Completion>),
    Step(StepReport),
}

impl Output {
    fn generation(&self) -> Option<&GenerateOutput> {
        match self {
            Output::Completion(c) => Some(&c.generation),
            Output::Step(StepReport::Planned(plan)) => Some(&plan.output.generation),
            Output::Step(_) => None,
        }
    }
}

/// Records the outcome and sends the final event.
pub(super) fn finish(
    shared: &Shared,
    job: &Job,
    result: Result<Output, EngineError>,
    started: Instant,
) {
    let metrics = &shared.metrics;
    let outcome = match &result {
        Ok(_) => Outcome::Ok,
        Err(EngineError::Cancelled(reason)) => {
            metrics.cancelled(*reason);
            Outcome::Cancelled
        }
        Err(EngineError::DeadlineExceeded) => {
            metrics.cancelled(CancelReason::Deadline);
            Outcome::Cancelled
        }
        Err(EngineError::Panicked(_)) => Outcome::Panicked,
        Err(e) if e.is_client_error() => Outcome::ClientError,
        Err(_) => Outcome::ServerError,
    };
    metrics.outcome(outcome);
    let now = Instant::now();
    metrics
        .job_duration
        .record((now - job.submitted_at).as_secs_f64());
    shared.record_service_time(now - started);
    match &result {
        Ok(output) => tracing::info!(
            tokens = output.generation().map_or(0, |g| g.usage.completion_tokens),
            ms = (now - started).as_secs_f64() * 1e3,
            "done"
        ),
        Err(e) => tracing::info!(error = %e, "failed"),
    }
    let event = match (result, &job.task) {
        (Ok(Output::Completion(c)), _) => Event::Done(Box::new(Ok(*c))),
        (Ok(Output::Step(report)), _) => Event::StepDone(Ok(report)),
        (Err(e), Task::Session(_)) => Event::StepDone(Err(e)),
        (Err(e), _) => Event::Done(Box::new(Err(e))),
    };
    // The caller may be gone already; nothing to do then.
    let _ = job.events.send(event);
}

impl Shared {
    fn load_failed(&self, message: String) {
        tracing::error!(error = %message, "the model failed to load");
        self.set_state(EngineState::Failed(message));
        self.queue.close();
    }

    fn loaded(&self, model: String, preprocessor: Option<Arc<Preprocessor>>) {
        tracing::info!(%model, "model loaded; serving");
        self.set_model(model);
        // Before `Ready`: a request admitted from now on finds the preprocessor.
        self.set_preprocessor(preprocessor);
        self.set_state(EngineState::Ready);
    }
}
