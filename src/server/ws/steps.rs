//! The session's model steps in order, at most one on the engine at a time: the session state
//! travels with each step, so the next may only start when the last is done. Audio that arrives while
//! a step runs is merged into one step, and a newer frame's prefix replaces a waiting one.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::engine::{Engine, EngineError, Event, JobHandle, Submission, Task};
use crate::pipeline::session::{DrivingSession, SessionJob, SessionStep, StepReport};
use crate::pipeline::PipelineError;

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

pub struct Steps {
    session: Arc<Mutex<DrivingSession>>,
    engine: Engine,
    session_id: String,
    waiting: VecDeque<Step>,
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
        if let Some(f) = &self.in_flight {
            if f.step.command.as_deref() == Some(command) {
                f.handle.cancel();
            }
        }
    }

    /// Whether any step is queued or running.
    pub fn is_busy(&self) -> bool {
        self.in_flight.is_some() || !self.waiting.is_empty()
    }

    /// When a step refused by a full queue is offered again.
    pub fn retry_at(&self) -> Option<Instant> {
        self.retry_at
    }

    /// Offers the next step to the engine unless one is running. A step the engine refuses for good
    /// (loading, shutting down) comes back as a failed `Done`.
    pub fn pump(&mut self) -> Option<StepEvent> {
        if self.in_flight.is_some() {
            return None;
        }
        if self.retry_at.is_some_and(|t| Instant::now() < t) {
            return None;
        }
        self.retry_at = None;
        let step = self.waiting.pop_front()?;
        self.submitted += 1;
        let submission = Submission {
            id: format!(
                "{}-{}-{}",
                self.session_id,
                self.submitted,
                step.step.name()
            ),
            task: Task::Session(SessionJob::new(self.session.clone(), step.step.clone())),
            deadline: step.deadline,
        };
        match self.engine.submit(submission) {
            Ok(handle) => {
                self.in_flight = Some(InFlight { handle, step });
                None
            }
            Err(EngineError::QueueFull { .. }) => {
                self.waiting.push_front(step);
                self.retry_at = Some(Instant::now() + RETRY_AFTER_FULL);
                None
            }
            Err(e) => Some(StepEvent::Done {
                step,
                result: Err(e),
            }),
        }
    }

    /// The running step's next event; waits forever while none runs (for `select!`).
    pub async fn next(&mut self) -> StepEvent {
        loop {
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
