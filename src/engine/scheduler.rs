//! Continuous batching on the worker thread (as TGI's and vLLM's schedulers, at CPU scale): requests
//! join and leave between steps. Each iteration admits what the queue holds (up to
//! `max_batch_size` sequences and the KV budget), then runs one step: a token for every prefilled
//! sequence and, in the same forward (chunked prefill beside decoding, as vLLM's), the next prompt
//! chunk of the oldest sequence still in its prefill — so a new request stalls the running streams
//! by one chunk's share of a step, not a pass of its own over the weights. Cancellation, deadlines and
//! stop rules are checked per sequence at every step; a session step (WebSocket) runs whole between
//! two iterations.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::Instant;

use super::backend::{Backend, Batcher, SequenceId, StepResult, StepToken};
use super::error::EngineError;
use super::task::{Event, Job, Task};
use super::worker::{cancelled, finish, run_job, Output};
use super::{EngineConfig, Shared};
use crate::generate::FinishReason;
use crate::panics::payload_message;
use crate::pipeline::PipelineError;

/// A job being served as a sequence.
struct Running {
    job: Job,
    id: SequenceId,
    kv_bytes: usize,
    prefilled: bool,
    first_token: bool,
    started: Instant,
    /// Tokens generated so far (for the metrics when it ends early).
    tokens: usize,
}

pub(super) fn run<B: Backend>(shared: &Shared, backend: &mut B, config: &EngineConfig) {
    let max_batch = config.max_batch_size.max(1);
    let kv_budget = config.kv_cache_bytes.unwrap_or(usize::MAX);
    let mut running: Vec<Running> = Vec::new();
    // Prepared sequences waiting for KV room, oldest first.
    let mut waiting: Vec<Running> = Vec::new();
    let mut next_id: SequenceId = 0;
    loop {
        let room = max_batch.saturating_sub(running.len() + waiting.len());
        let jobs = if running.is_empty() && waiting.is_empty() {
            match shared.queue.pop_batch(1) {
                Some(jobs) => jobs,
                None => break,
            }
        } else if room > 0 {
            shared.queue.try_pop_batch(room)
        } else {
            Vec::new()
        };
        for job in jobs {
            if let Task::Session(_) = job.task {
                run_job(shared, backend, job);
                continue;
            }
            next_id += 1;
            if let Some(r) = start(shared, backend, job, next_id) {
                waiting.push(r);
            }
        }
        if let Some(stats) = backend.prefix_cache_stats() {
            shared.metrics.prefix_cache(&stats);
        }
        admit(&mut running, &mut waiting, kv_budget);
        stop_cancelled(shared, backend, &mut running);
        stop_cancelled(shared, backend, &mut waiting);
        step(shared, backend, &mut running, config.prefill_chunk_tokens);
    }
}

/// Prepares a job's sequence (media, encoders, prompt); `None` when it was answered already.
fn start<B: Backend>(
    shared: &Shared,
    backend: &mut B,
    job: Job,
    id: SequenceId,
) -> Option<Running> {
    let started = Instant::now();
    shared
        .metrics
        .queue_wait
        .record((started - job.submitted_at).as_secs_f64());
    if let Some(reason) = job.stop_reason(started) {
        finish(shared, &job, Err(cancelled(reason)), started);
        return None;
    }
    let _ = job.events.send(Event::Started);
    let batcher = match batcher(backend) {
        Ok(batcher) => batcher,
        Err(e) => {
            finish(shared, &job, Err(e), started);
            return None;
        }
    };
    match guarded(|| batcher.start(id, &job.task)) {
        Ok(()) => {
            let kv_bytes = batcher.kv_bytes(id);
            shared.add_running(&job.cancel);
            shared.metrics.in_flight.increment(1.0);
            Some(Running {
                job,
                id,
                kv_bytes,
                prefilled: false,
                first_token: false,
                started,
                tokens: 0,
            })
        }
        Err(e) => {
            batcher.discard(id);
            finish(shared, &job, Err(e), started);
            None
        }
    }
}

/// Moves waiting sequences into the batch, oldest first, while their KV reservations fit (one
/// always may, so that a sequence larger than the whole budget still runs, alone).
fn admit(running: &mut Vec<Running>, waiting: &mut Vec<Running>, kv_budget: usize) {
    let mut used: usize = running.iter().map(|r| r.kv_bytes).sum();
    while let Some(next) = waiting.first() {
        if !running.is_empty() && used.saturating_add(next.kv_bytes) > kv_budget {
            break;
        }
        used = used.saturating_add(next.kv_bytes);
        running.push(waiting.remove(0));
    }
}

/// Ends the sequences whose caller left, whose deadline passed or that were cancelled.
fn stop_cancelled<B: Backend>(shared: &Shared, backend: &mut B, set: &mut Vec<Running>) {
    let now = Instant::now();
    let mut i = 0;
    while i < set.len() {
        match set[i].job.stop_reason(now) {
            Some(reason) => {
                let r = set.remove(i);
                end(shared, backend, r, Err(cancelled(reason)));
            }
            None => i += 1,
        }
    }
}

/// One step: a token for every prefilled sequence, a prompt chunk of the oldest other one.
fn step<B: Backend>(
    shared: &Shared,
    backend: &mut B,
    running: &mut Vec<Running>,
    chunk_tokens: usize,
) {
    let ids: Vec<SequenceId> = running
        .iter()
        .filter(|r| r.prefilled)
        .map(|r| r.id)
        .collect();
    let prefill = running.iter().find(|r| !r.prefilled).map(|r| r.id);
    if ids.is_empty() && prefill.is_none() {
        return;
    }
    if !ids.is_empty() {
        shared.metrics.decode_batch.record(ids.len() as f64);
    }
    let result =
        batcher(backend).and_then(|batcher| guarded(|| batcher.step(&ids, prefill, chunk_tokens)));
    let StepResult { tokens, prefilled } = match result {
        Ok(outcome) => outcome,
        Err(e) => {
            // The step failed as a whole (or panicked outside a forward): every sequence in it
            // fails. A sequence whose own rows fail is its token's error instead (the pipeline
            // reruns a failed batched forward per sequence).
            let message = e.to_string();
            let in_step = |r: &Running| ids.contains(&r.id) || Some(r.id) == prefill;
            let (failed, kept): (Vec<Running>, Vec<Running>) =
                std::mem::take(running).into_iter().partition(in_step);
            *running = kept;
            for r in failed {
                end(shared, backend, r, Err(step_error(&e, &message)));
            }
            return;
        }
    };
    if let (Some(id), Some(done)) = (prefill, prefilled) {
        if let Some(pos) = running.iter().position(|r| r.id == id) {
            match done {
                Ok(done) => running[pos].prefilled = done,
                Err(e) => {
                    let r = running.remove(pos);
                    end(shared, backend, r, Err(EngineError::from(e)));
                }
            }
        }
    }
    let mut finished = Vec::new();
    for (id, token) in ids.iter().zip(tokens) {
        let Some(r) = running.iter_mut().find(|r| r.id == *id) else {
            continue;
        };
        match token {
            Ok(StepToken { delta, finish }) => {
                r.tokens += 1;
                if !delta.is_empty() {
                    if !r.first_token {
                        r.first_token = true;
                        shared
                            .metrics
                            .ttft
                            .record(r.job.submitted_at.elapsed().as_secs_f64());
                    }
                    if r.job.events.send(Event::Token(delta)).is_err() {
                        r.job.cancel.cancel(super::CancelReason::ClientGone);
                    }
                }
                if let Some(reason) = finish {
                    finished.push((*id, Ok(reason)));
                }
            }
            Err(e) => finished.push((*id, Err(EngineError::from(e)))),
        }
    }
    for (id, outcome) in finished {
        let Some(pos) = running.iter().position(|r| r.id == id) else {
            continue;
        };
        let r = running.remove(pos);
        match outcome {
            Ok(reason) => complete(shared, backend, r, reason),
            Err(e) => end(shared, backend, r, Err(e)),
        }
    }
}

/// The error each sequence of a failed step gets.
fn step_error(e: &EngineError, message: &str) -> EngineError {
    match e {
        EngineError::Panicked(_) => EngineError::Panicked(message.to_string()),
        // A step over many requests failing is the server's fault, not any one request's.
        _ => EngineError::from(PipelineError::ServerFault(format!(
            "batched decode step failed: {message}"
        ))),
    }
}

/// A sequence that reached its end: its completion, and the streamer's last text as a token.
fn complete<B: Backend>(shared: &Shared, backend: &mut B, r: Running, reason: FinishReason) {
    let result = batcher(backend).and_then(|batcher| guarded(|| batcher.finish(r.id, reason)));
    let result = match result {
        Ok((completion, tail)) => {
            if !tail.is_empty() {
                let _ = r.job.events.send(Event::Token(tail));
            }
            shared
                .metrics
                .generated_tokens
                .increment(completion.generation.usage.completion_tokens as u64);
            Ok(Output::Completion(Box::new(completion)))
        }
        Err(e) => Err(e),
    };
    retire(shared, &r);
    finish(shared, &r.job, result, r.started);
}

/// A sequence stopped without a completion (cancelled, failed).
fn end<B: Backend>(
    shared: &Shared,
    backend: &mut B,
    r: Running,
    result: Result<Output, EngineError>,
) {
    if let Some(batcher) = backend.batcher() {
        batcher.discard(r.id);
    }
    shared.metrics.generated_tokens.increment(r.tokens as u64);
    retire(shared, &r);
    finish(shared, &r.job, result, r.started);
}

fn retire(shared: &Shared, r: &Running) {
    shared.metrics.in_flight.decrement(1.0);
    shared.remove_running(&r.job.cancel);
}

/// The backend's batcher. `run` is only entered for a backend that has one, so an `Err` is a
/// backend that stopped batching mid-run: the job gets a server fault rather than no answer.
fn batcher<B: Backend>(backend: &mut B) -> Result<&mut dyn Batcher, EngineError> {
    backend.batcher().ok_or_else(|| {
        EngineError::from(PipelineError::ServerFault(
            "the backend no longer batches".into(),
        ))
    })
}

/// Runs a backend call on the compute pool (`threads::on_pool`: its parallel loops then split by
/// work stealing), containing a panic as that call's error.
fn guarded<T: Send>(f: impl FnOnce() -> Result<T, PipelineError> + Send) -> Result<T, EngineError> {
    match crate::threads::on_pool(|| catch_unwind(AssertUnwindSafe(f))) {
        Ok(result) => result.map_err(EngineError::from),
        Err(payload) => {
            let message = payload_message(&*payload);
            tracing::error!(panic = %message, "a request panicked in the model worker; contained");
            Err(EngineError::Panicked(message))
        }
    }
}
