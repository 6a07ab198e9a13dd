//! The inference engine: one model on a dedicated worker thread, fed through a bounded admission
//! queue, streaming tokens back over channels.
//!
//! Front ends (HTTP, WebSocket) prepare chat and plan requests off the async threads with the
//! backend's [`Engine::preprocessor`] (media, template, tokens: host work the worker never does),
//! then call [`Engine::submit`] and read [`Event`]s from the returned [`JobHandle`]; dropping the
//! handle, or cancelling its token, stops the work at the next token and frees its KV cache. Deadlines are checked at dequeue and between tokens. Batching can be added
//! behind `submit` (the worker would take several jobs from `pop_batch` at once) without changing
//! this interface.

pub mod backend;
pub mod cancel;
mod error;
pub mod metrics;
pub mod pipeline_backend;
mod queue;
mod scheduler;
pub mod task;
mod worker;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::mpsc;

pub use backend::{Backend, Batcher, SequenceId, StepToken};
pub use cancel::{CancelReason, CancelToken};
pub use error::EngineError;
pub use metrics::{EngineMetrics, MetricsRegistry};
pub use pipeline_backend::PipelineBackend;
pub use task::{Completion, Event, JobHandle, Submission, Task};

use crate::pipeline::{Preprocessor, RequestLimits};
use queue::{AdmissionQueue, PushError};
use task::Job;

/// The name of the model's worker thread (in logs, profilers and the preprocessor's record).
pub const WORKER_THREAD_NAME: &str = "echovla-model";

#[derive(Debug, Clone, PartialEq)]
pub struct EngineConfig {
    /// Requests that may wait for the model; one more beyond these is refused.
    pub queue_capacity: usize,
    /// Handed to the backend once it is loaded ([`Backend::apply_limits`]): the server's limits as
    /// the pipeline checks them. `None` keeps the backend's own.
    pub request_limits: Option<RequestLimits>,
    /// Sequences decoded together in one batched step (continuous batching); 1 serves one request
    /// at a time.
    pub max_batch_size: usize,
    /// KV-cache memory the running sequences may reserve together (each its prompt plus
    /// `max_new_tokens`); a sequence that does not fit waits for others to finish. `None`: no cap.
    pub kv_cache_bytes: Option<usize>,
    /// Prompt tokens a step prefills beside the sequences it decodes (a prompt alone goes
    /// through in chunks of 512): more gets a new request its first token sooner, fewer keeps the
    /// running streams' inter-token latency down (benches/RESULTS.md).
    pub prefill_chunk_tokens: usize,
}

impl Default for EngineConfig {
    fn default() -> Self {
        Self {
            queue_capacity: 16,
            request_limits: None,
            max_batch_size: 8,
            kv_cache_bytes: None,
            prefill_chunk_tokens: 32,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EngineState {
    Loading,
    Ready,
    Failed(String),
    /// Shutting down: no new work is admitted.
    Draining,
}

pub(crate) struct Shared {
    queue: AdmissionQueue<Job>,
    state: RwLock<EngineState>,
    model: RwLock<Option<String>>,
    /// The loaded backend's, for the server's validation stage.
    preprocessor: RwLock<Option<Arc<Preprocessor>>>,
    /// Cancel tokens of the jobs on the worker (several when batching).
    running: Mutex<Vec<CancelToken>>,
    metrics: EngineMetrics,
    /// Moving average of one job's service time, for `Retry-After`.
    service_ms_avg: AtomicU64,
}

impl Shared {
    fn set_state(&self, state: EngineState) {
        let mut current = self.state.write().unwrap_or_else(|p| p.into_inner());
        // Draining is final: a load that finishes during shutdown does not reopen the server.
        if *current != EngineState::Draining {
            *current = state;
        }
    }

    fn set_model(&self, name: String) {
        *self.model.write().unwrap_or_else(|p| p.into_inner()) = Some(name);
    }

    fn set_preprocessor(&self, preprocessor: Option<Arc<Preprocessor>>) {
        *self.preprocessor.write().unwrap_or_else(|p| p.into_inner()) = preprocessor;
    }

    fn add_running(&self, token: &CancelToken) {
        self.running
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(token.clone());
    }

    fn remove_running(&self, token: &CancelToken) {
        self.running
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .retain(|t| !t.same_as(token));
    }

    fn record_service_time(&self, took: Duration) {
        let ms = took.as_millis().min(u64::MAX as u128) as u64;
        let old = self.service_ms_avg.load(Ordering::Relaxed);
        let new = if old == 0 { ms } else { (old * 7 + ms) / 8 };
        self.service_ms_avg.store(new, Ordering::Relaxed);
    }
}

/// A cheap, cloneable handle to the engine.
#[derive(Clone)]
pub struct Engine {
    shared: Arc<Shared>,
    worker: Arc<Mutex<Option<JoinHandle<()>>>>,
}

impl Engine {
    /// Starts the worker thread, which first runs `load` (the server answers 503 meanwhile).
    pub fn start<B, F>(config: &EngineConfig, registry: &MetricsRegistry, load: F) -> Engine
    where
        B: Backend,
        F: FnOnce() -> Result<B, String> + Send + 'static,
    {
        let metrics = EngineMetrics::new(registry);
        let shared = Arc::new(Shared {
            queue: AdmissionQueue::new(config.queue_capacity.max(1), metrics.queue_depth.clone()),
            state: RwLock::new(EngineState::Loading),
            model: RwLock::new(None),
            preprocessor: RwLock::new(None),
            running: Mutex::new(Vec::new()),
            metrics,
            service_ms_avg: AtomicU64::new(0),
        });
        let worker_shared = shared.clone();
        let worker_config = config.clone();
        let worker = std::thread::Builder::new()
            .name(WORKER_THREAD_NAME.into())
            .spawn(move || worker::run(worker_shared, load, worker_config));
        let worker = match worker {
            Ok(handle) => Some(handle),
            Err(e) => {
                shared.set_state(EngineState::Failed(format!(
                    "cannot start the model thread: {e}"
                )));
                None
            }
        };
        Engine {
            shared,
            worker: Arc::new(Mutex::new(worker)),
        }
    }

    pub fn state(&self) -> EngineState {
        self.shared
            .state
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// The loaded model's id; `None` while loading.
    pub fn model_name(&self) -> Option<String> {
        self.shared
            .model
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    pub fn queue_capacity(&self) -> usize {
        self.shared.queue.capacity()
    }

    /// Whether work is admitted now; the refusal `submit` would give otherwise.
    fn admitting(&self) -> Result<(), EngineError> {
        match self.state() {
            EngineState::Ready => Ok(()),
            EngineState::Loading => Err(EngineError::Loading),
            EngineState::Failed(message) => Err(EngineError::LoadFailed(message)),
            EngineState::Draining => Err(EngineError::ShuttingDown),
        }
    }

    /// What prepares the loaded backend's prompts, for the validation stage (see
    /// [`Task::Prepared`]): `Ok(None)` for a backend without one, which takes requests as validated;
    /// while no work is admitted (loading, draining), the refusal `submit` would give.
    pub fn preprocessor(&self) -> Result<Option<Arc<Preprocessor>>, EngineError> {
        self.admitting()?;
        Ok(self
            .shared
            .preprocessor
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone())
    }

    /// Refuses as [`Engine::submit`] would if a task came now (loading, draining, a full queue). The
    /// server asks before it validates and preprocesses a request (media decoding, log-mel,
    /// templating), so that an overloaded server does not do that work only to answer 429;
    /// `submit` still decides, as the queue may fill in between.
    pub fn check_admission(&self) -> Result<(), EngineError> {
        self.admitting()?;
        let queue = &self.shared.queue;
        if queue.len() >= queue.capacity() {
            return Err(self.queue_full());
        }
        Ok(())
    }

    fn queue_full(&self) -> EngineError {
        EngineError::QueueFull {
            capacity: self.shared.queue.capacity(),
            retry_after_s: self.retry_after_s(),
        }
    }

    /// Admits a task or refuses it at once (loading, draining, queue full).
    pub fn submit(&self, submission: Submission) -> Result<JobHandle, EngineError> {
        self.admitting()?;
        let (tx, rx) = mpsc::unbounded_channel();
        let cancel = CancelToken::new();
        let deadline = submission.deadline;
        let job = Job {
            id: submission.id.clone(),
            task: submission.task,
            deadline,
            cancel: cancel.clone(),
            events: tx,
            submitted_at: Instant::now(),
        };
        match self.shared.queue.try_push(job) {
            Ok(_) => Ok(JobHandle::new(submission.id, rx, cancel, deadline)),
            Err(PushError::Full(_)) => Err(self.queue_full()),
            Err(PushError::Closed(_)) => Err(EngineError::ShuttingDown),
        }
    }

    /// Roughly when a slot frees up: the queue's length times the average service time.
    fn retry_after_s(&self) -> u64 {
        let avg_ms = self.shared.service_ms_avg.load(Ordering::Relaxed).max(1000);
        let waiting = self.shared.queue.len() as u64 + 1;
        (avg_ms * waiting).div_ceil(1000).clamp(1, 600)
    }

    /// Stops admitting work; queued and running jobs go on (see [`Engine::cancel_all`]).
    pub fn begin_drain(&self) {
        *self.shared.state.write().unwrap_or_else(|p| p.into_inner()) = EngineState::Draining;
        self.shared.queue.close();
    }

    /// Cancels the running job and everything queued.
    pub fn cancel_all(&self, reason: CancelReason) {
        self.shared.queue.for_each(|job| job.cancel.cancel(reason));
        for token in self
            .shared
            .running
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
        {
            token.cancel(reason);
        }
    }

    /// Waits up to `timeout` for the worker thread to exit (after [`Engine::begin_drain`]); whether it did.
    pub fn wait_stopped(&self, timeout: Duration) -> bool {
        let until = Instant::now() + timeout;
        let mut slot = self.worker.lock().unwrap_or_else(|p| p.into_inner());
        let Some(handle) = slot.as_ref() else {
            return true;
        };
        while !handle.is_finished() {
            if Instant::now() >= until {
                return false;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        if let Some(handle) = slot.take() {
            let _ = handle.join();
        }
        true
    }
}

#[cfg(test)]
mod tests;
