//! A session step as engine work: the session's state rides along with each step, so that model
//! calls stay on the engine's worker thread while the session itself belongs to its connection.

use std::ops::ControlFlow;
use std::sync::{Arc, Mutex};

use serde::Serialize;

use super::{CommandSpec, DrivingSession, PrefixSpec, PreparedPrefix, SessionPlan};
use crate::pipeline::{Pipeline, PipelineError, Timings};

/// One step of a session, run on the model's thread.
#[derive(Clone)]
pub struct SessionJob {
    pub session: Arc<Mutex<DrivingSession>>,
    pub step: SessionStep,
    /// The host work of the step's prefix, done before the queue (a `Prefix` or `Start` step on a
    /// frame the session does not hold); the worker prepares it itself when `None`.
    pub prefix: Option<Arc<PreparedPrefix>>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum SessionStep {
    /// Prefill the prefix of a (new) frame while no command is open.
    Prefix(PrefixSpec),
    /// Open a command on the prefix of `prefix`.
    Start {
        prefix: PrefixSpec,
        /// Boxed: with its ego state, far larger than the other steps.
        command: Box<CommandSpec>,
    },
    /// Mono samples of the open command, at its input rate.
    Audio(Vec<f32>),
    /// The command's audio is complete: finish the prompt and generate.
    End,
    /// Drop the open command.
    Cancel,
}

impl SessionStep {
    /// The step's name in logs.
    pub fn name(&self) -> &'static str {
        match self {
            SessionStep::Prefix(_) => "prefix",
            SessionStep::Start { .. } => "start",
            SessionStep::Audio(_) => "audio",
            SessionStep::End => "end",
            SessionStep::Cancel => "cancel",
        }
    }
}

impl std::fmt::Debug for SessionJob {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionJob")
            .field("step", &self.step.name())
            .finish_non_exhaustive()
    }
}

/// The prefix after a `Prefix` or `Start` step.
#[derive(Debug, Clone, Serialize)]
pub struct PrefixReport {
    /// Tokens cached for it.
    pub tokens: usize,
    /// Whether it was prefilled now (false: it was already cached).
    pub rebuilt: bool,
    pub timings: Timings,
}

/// What a step did.
#[derive(Debug, Clone)]
pub enum StepReport {
    Prefix(PrefixReport),
    Started(PrefixReport),
    /// Audio rows cached so far for the open command.
    Audio {
        rows_cached: usize,
    },
    Planned(Box<SessionPlan>),
    Cancelled,
}

impl SessionJob {
    pub fn new(session: Arc<Mutex<DrivingSession>>, step: SessionStep) -> Self {
        Self {
            session,
            step,
            prefix: None,
        }
    }

    /// The step with its prefix prepared.
    pub fn with_prefix(mut self, prefix: Arc<PreparedPrefix>) -> Self {
        self.prefix = Some(prefix);
        self
    }

    /// Runs the step; `on_text` streams generated text (only `End` generates) and may cancel.
    pub fn run(
        &self,
        p: &Pipeline,
        on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
    ) -> Result<StepReport, PipelineError> {
        let mut session = match self.session.lock() {
            Ok(guard) => guard,
            // A step panicked half-way (the worker contained it): nothing cached can be trusted.
            Err(poisoned) => {
                let mut guard = poisoned.into_inner();
                guard.reset();
                self.session.clear_poison();
                guard
            }
        };
        Ok(match &self.step {
            SessionStep::Prefix(spec) => {
                StepReport::Prefix(session.use_prefix(p, spec, self.prefix.as_deref())?)
            }
            SessionStep::Start { prefix, command } => StepReport::Started(session.open_command(
                p,
                prefix,
                (**command).clone(),
                self.prefix.as_deref(),
            )?),
            SessionStep::Audio(samples) => StepReport::Audio {
                rows_cached: session.push_audio(p, samples)?,
            },
            SessionStep::End => StepReport::Planned(Box::new(session.finish_command(p, on_text)?)),
            SessionStep::Cancel => {
                session.cancel_command();
                StepReport::Cancelled
            }
        })
    }
}
