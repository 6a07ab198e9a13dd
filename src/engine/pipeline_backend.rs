//! The real backend: a loaded [`Pipeline`] plus the plan parser configured for its output format.

use std::ops::ControlFlow;

use super::backend::Backend;
use super::task::{Completion, Task};
use crate::pipeline::session::{SessionJob, StepReport};
use crate::pipeline::{Pipeline, PipelineError};
use crate::plan::PlanParser;

pub struct PipelineBackend {
    pipeline: Pipeline,
    parser: PlanParser,
}

impl PipelineBackend {
    pub fn new(mut pipeline: Pipeline, parser: PlanParser) -> Self {
        // Plans from `Pipeline::plan` (plan requests, sessions) read trajectories in the same frame.
        pipeline.plan_frame = parser.frame();
        Self { pipeline, parser }
    }
}

impl Backend for PipelineBackend {
    fn model_name(&self) -> String {
        self.pipeline.name.clone()
    }

    fn run(
        &mut self,
        task: &Task,
        on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
    ) -> Result<Completion, PipelineError> {
        let (conversation, options) = match task {
            Task::Chat {
                conversation,
                options,
            } => (conversation, options),
            // The driving prompt, plan parsing and acoustic arousal of `Pipeline::plan`, which
            // streamed sessions (`pipeline::session`) share.
            Task::Plan(req) => {
                let out = self.pipeline.plan(req, on_text)?;
                return Ok(Completion {
                    generation: out.generation,
                    plan: out.plan,
                });
            }
            Task::Session(job) => {
                return Err(PipelineError::InvalidRequest(format!(
                    "session step {} sent as a request",
                    job.step.name()
                )))
            }
        };
        let generation = self.pipeline.run(conversation, options, None, on_text)?;
        let plan = self.parser.parse(&generation.text);
        Ok(Completion { generation, plan })
    }

    fn session(
        &mut self,
        job: &SessionJob,
        on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
    ) -> Result<StepReport, PipelineError> {
        job.run(&self.pipeline, on_text)
    }
}
