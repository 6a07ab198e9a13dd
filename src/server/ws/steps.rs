//! The session's model steps in order, at most one on the engine at a time: the session state
//! travels with each step, so the next may only start when the last is done. Audio that arrives while
//! a step runs is merged into one step, and a newer frame's prefix replaces a waiting one. A step on
//! a frame the session does not hold has its prefix prepared first (the frame decoded and resized,
//! the prompt tokenized) on tokio's blocking pool, so the model's thread only runs the model on it.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::task::JoinHandle;

use crate::engine::{CancelReason, Engine, EngineError, Event, JobHandle, Submission, Task};
use crate::pipeline::session::{
    DrivingSession, PrefixSpec, PreparedPrefix, SessionJob, SessionStep, StepReport,
};
use crate::pipeline::{PipelineError, Preprocessor};

/// How long a step refused by a full queue waits before it is offered again.
const RETRY_AFTER_FULL: Duration = Duration::from_millis(50);

/// A step with what it belongs to.
#[derive(Debug, Clone)]
pub struct Step {
    pub step: SessionStep,
    /// The command it serves (`None`: a frame's prefix while no command is open).
    pub command: Option<String>,
    pub deadline: Option<Instant>,
}

/// What [`Steps::next`] reports.
// Handled as soon as it is produced: boxing `Done` would only add an allocation.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum StepEvent {
    Token {
        command: Option<String>,
        text: String,
    },
    Done {
        step: Step,
        result: Result<StepReport, EngineError>,
    },
}

struct InFlight {
    handle: JobHandle,
    step: Step,
}

/// A step whose prefix is being prepared, before it is submitted.
struct Preparing {
    task: JoinHandle<Result<PreparedPrefix, PipelineError>>,
    step: Step,
    /// Its command was dropped meanwhile: it ends cancelled, never submitted.
    cancelled: bool,
}

pub struct Steps {
    session: Arc<Mutex<DrivingSession>>,
    engine: Engine,
    session_id: String,
    waiting: VecDeque<Step>,
    preparing: Option<Preparing>,
    /// The next step to submit, its prefix prepared, refused by a full queue.
    ready: Option<(Step, Option<Arc<PreparedPrefix>>)>,
    in_flight: Option<InFlight>,
    retry_at: Option<Instant>,
    submitted: u64,
}

/// Appends `step` to `waiting`, merged into the last waiting step where that changes nothing the
/// model computes: audio of one command concatenates; a frame's prefix supersedes the previous one.
fn enqueue(waiting: &mut VecDeque<Step>, step: Step) {
    if let Some(last) = waiting.back_mut() {
        match (&mut last.step, &step.step) {
            (SessionStep::Audio(samples), SessionStep::Audio(more))
                if last.command == step.command =>
            {
                samples.extend_from_slice(more);
                return;
            }
            (SessionStep::Prefix(_), SessionStep::Prefix(_))
                if last.command.is_none() && step.command.is_none() =>
            {
                *last = step;
                return;
            }
            _ => {}
        }
    }
    waiting.push_back(step);
}

impl Steps {
    pub fn new(session: DrivingSession, engine: Engine, session_id: String) -> Self {
        Self {
            session: Arc::new(Mutex::new(session)),
            engine,
            session_id,
            waiting: VecDeque::new(),
            preparing: None,
            ready: None,
            in_flight: None,
            retry_at: None,
            submitted: 0,
        }
    }

    /// Queues a step, merging audio into a waiting audio step of the same command and letting a
    /// frame's prefix replace a waiting one.
    pub fn push(&mut self, step: Step) {
        enqueue(&mut self.waiting, step);
    }

    /// Forgets the waiting steps of `command` and cancels its running one.
    pub fn drop_command(&mut self, command: &str) {
        self.waiting
            .retain(|s| s.command.as_deref() != Some(command));
        if self
            .ready
            .as_ref()
            .is_some_and(|(s, _)| s.command.as_deref() == Some(command))
        {
            self.ready = None;
        }
        if let Some(p) = &mut self.preparing {
            if p.step.command.as_deref() == Some(command) {
                p.cancelled = true;
            }
        }
        if let Some(f) = &self.in_flight {
            if f.step.command.as_deref() == Some(command) {
                f.handle.cancel();
            }
        }
    }

    /// Whether any step is queued or running.
    pub fn is_busy(&self) -> bool {
        self.in_flight.is_some()
            || self.preparing.is_some()
            || self.ready.is_some()
            || !self.waiting.is_empty()
    }

    /// When a step refused by a full queue is offered again.
    pub fn retry_at(&self) -> Option<Instant> {
        self.retry_at
    }

    /// Offers the next step to the engine unless one is running. A step the engine refuses for good
    /// (loading, shutting down) comes back as a failed `Done`.
    pub fn pump(&mut self) -> Option<StepEvent> {
        if self.in_flight.is_some() || self.preparing.is_some() {
            return None;
        }
        if self.retry_at.is_some_and(|t| Instant::now() < t) {
            return None;
        }
        self.retry_at = None;
        let (step, prefix) = match self.ready.take() {
            Some(ready) => ready,
            None => {
                let step = self.waiting.pop_front()?;
                match self.prefix_to_prepare(&step) {
                    Ok(None) => (step, None),
                    Ok(Some((pre, spec))) => {
                        let task =
                            tokio::task::spawn_blocking(move || PreparedPrefix::new(&pre, &spec));
                        self.preparing = Some(Preparing {
                            task,
                            step,
                            cancelled: false,
                        });
                        return None;
                    }
                    Err(e) => {
                        return Some(StepEvent::Done {
                            step,
                            result: Err(e),
                        })
                    }
                }
            }
        };
        self.submit(step, prefix)
    }

    /// The preprocessor and the spec of a step's prefix when it needs preparing: a `Prefix` or
    /// `Start` step on a frame the session does not hold, for a backend with a preprocessor.
    fn prefix_to_prepare(
        &self,
        step: &Step,
    ) -> Result<Option<(Arc<Preprocessor>, PrefixSpec)>, EngineError> {
        let spec = match &step.step {
            SessionStep::Prefix(spec) | SessionStep::Start { prefix: spec, .. } => spec,
            _ => return Ok(None),
        };
        let Some(pre) = self.engine.preprocessor()? else {
            return Ok(None);
        };
        // No step of this session runs now: the lock is free.
        let held = self
            .session
            .lock()
            .is_ok_and(|session| session.holds_prefix(spec));
        Ok((!held).then(|| (pre, spec.clone())))
    }

    /// Submits a step; one refused by a full queue is offered again shortly.
    fn submit(&mut self, step: Step, prefix: Option<Arc<PreparedPrefix>>) -> Option<StepEvent> {
        self.submitted += 1;
        let mut job = SessionJob::new(self.session.clone(), step.step.clone());
        if let Some(prefix) = &prefix {
            job = job.with_prefix(prefix.clone());
        }
        let submission = Submission {
            id: format!(
                "{}-{}-{}",
                self.session_id,
                self.submitted,
                step.step.name()
            ),
            task: Task::Session(job),
            deadline: step.deadline,
        };
        match self.engine.submit(submission) {
            Ok(handle) => {
                self.in_flight = Some(InFlight { handle, step });
                None
            }
            Err(EngineError::QueueFull { .. }) => {
                self.ready = Some((step, prefix));
                self.retry_at = Some(Instant::now() + RETRY_AFTER_FULL);
                None
            }
            Err(e) => Some(StepEvent::Done {
                step,
                result: Err(e),
            }),
        }
    }

    /// The end of a prefix's preparation: the step submitted, or its `Done` (failed, cancelled).
    fn prepared(
        &mut self,
        step: Step,
        cancelled: bool,
        joined: Result<Result<PreparedPrefix, PipelineError>, tokio::task::JoinError>,
    ) -> Option<StepEvent> {
        let result = match joined {
            _ if cancelled => Err(EngineError::Cancelled(CancelReason::Requested)),
            Ok(Ok(prefix)) => return self.submit(step, Some(Arc::new(prefix))),
            Ok(Err(e)) => {
                // As a prefix that failed on the worker leaves the session.
                if let Ok(mut session) = self.session.lock() {
                    session.prefix_failed();
                }
                Err(EngineError::from(e))
            }
            Err(e) => Err(EngineError::from(PipelineError::ServerFault(format!(
                "the prefix's preparation did not finish: {e}"
            )))),
        };
        Some(StepEvent::Done { step, result })
    }

    /// The running step's next event (a step whose prefix is being prepared is submitted once it
    /// is); waits forever while none runs (for `select!`).
    pub async fn next(&mut self) -> StepEvent {
        loop {
            if let Some(p) = self.preparing.as_mut() {
                let joined = (&mut p.task).await;
                let Some(Preparing {
                    step, cancelled, ..
                }) = self.preparing.take()
                else {
                    continue;
                };
                match self.prepared(step, cancelled, joined) {
                    Some(event) => return event,
                    None => continue,
                }
            }
            let Some(f) = self.in_flight.as_mut() else {
                return std::future::pending().await;
            };
            let event = f.handle.next().await;
            match event {
                Some(Event::Started) => continue,
                Some(Event::Token(text)) => {
                    return StepEvent::Token {
                        command: f.step.command.clone(),
                        text,
                    }
                }
                Some(Event::StepDone(result)) => {
                    let step = self.take_in_flight();
                    return StepEvent::Done { step, result };
                }
                // The engine ends a step it never ran (its deadline passed, it was cancelled) with a
                // plain `Done`: pass that error on, typed, so the client sees `deadline_exceeded`
                // and not a missing worker.
                Some(Event::Done(result)) => {
                    let step = self.take_in_flight();
                    let error = match *result {
                        Err(e) => e,
                        Ok(_) => EngineError::Backend(Box::new(PipelineError::ServerFault(
                            "a session step ended with a request's completion".into(),
                        ))),
                    };
                    return StepEvent::Done {
                        step,
                        result: Err(error),
                    };
                }
                // The channel closed without an end: the worker is gone.
                None => {
                    let step = self.take_in_flight();
                    return StepEvent::Done {
                        step,
                        result: Err(EngineError::WorkerGone),
                    };
                }
            }
        }
    }

    fn take_in_flight(&mut self) -> Step {
        self.in_flight
            .take()
            .map(|f| f.step)
            .expect("a step is in flight while its events arrive")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::session::{PrefixSpec, SessionFrame};

    fn step(step: SessionStep, command: Option<&str>) -> Step {
        Step {
            step,
            command: command.map(str::to_string),
            deadline: None,
        }
    }

    fn prefix(seq: u64) -> SessionStep {
        SessionStep::Prefix(PrefixSpec {
            frame: Some(SessionFrame {
                seq,
                timestamp_s: 0.0,
                ego: None,
                image: Arc::new(crate::pipeline::request::EncodedMedia {
                    bytes: Vec::new(),
                    origin: "f".into(),
                }),
            }),
            ..PrefixSpec::default()
        })
    }

    #[test]
    fn audio_merges_within_a_command_and_prefixes_supersede() {
        let mut q = VecDeque::new();
        enqueue(&mut q, step(prefix(1), None));
        enqueue(&mut q, step(prefix(2), None));
        assert_eq!(q.len(), 1);
        assert_eq!(
            q[0].step,
            prefix(2),
            "the newer frame's prefix replaces the waiting one"
        );
        enqueue(&mut q, step(SessionStep::Audio(vec![1.0, 2.0]), Some("a")));
        enqueue(&mut q, step(SessionStep::Audio(vec![3.0]), Some("a")));
        enqueue(&mut q, step(SessionStep::Audio(vec![4.0]), Some("b")));
        enqueue(&mut q, step(SessionStep::End, Some("b")));
        enqueue(&mut q, step(SessionStep::Audio(vec![5.0]), Some("b")));
        let steps: Vec<_> = q
            .iter()
            .map(|s| (s.step.clone(), s.command.clone()))
            .collect();
        assert_eq!(
            steps,
            vec![
                (prefix(2), None),
                (SessionStep::Audio(vec![1.0, 2.0, 3.0]), Some("a".into())),
                (SessionStep::Audio(vec![4.0]), Some("b".into())),
                (SessionStep::End, Some("b".into())),
                (SessionStep::Audio(vec![5.0]), Some("b".into())),
            ]
        );
        // A command's prefix (a WAV command waiting for its header) is not replaced by a frame's.
        let mut q = VecDeque::new();
        enqueue(&mut q, step(prefix(1), Some("a")));
        enqueue(&mut q, step(prefix(2), None));
        assert_eq!(q.len(), 2);
    }
}
