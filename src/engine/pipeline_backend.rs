//! The real backend: a loaded [`Pipeline`]. Plan tasks go through [`Pipeline::plan`] (driving
//! prompts, acoustic arousal); chat tasks through [`Pipeline::run`], their text parsed as a plan with
//! the same frame and spacing.

use std::ops::ControlFlow;

use super::backend::Backend;
use super::task::{Completion, Task};
use crate::pipeline::session::{SessionJob, StepReport};
use crate::pipeline::{Pipeline, PipelineError, RequestLimits, WAYPOINT_SPACING_S};
use crate::plan::PlanParser;

pub struct PipelineBackend {
    pipeline: Pipeline,
    parser: PlanParser,
}

impl PipelineBackend {
    pub fn new(pipeline: Pipeline) -> Result<Self, PipelineError> {
        let parser = PlanParser::new(pipeline.plan_frame, WAYPOINT_SPACING_S)?;
        Ok(Self { pipeline, parser })
    }
}

impl Backend for PipelineBackend {
    fn model_name(&self) -> String {
        self.pipeline.name.clone()
    }

    fn apply_limits(&mut self, limits: &RequestLimits) {
        self.pipeline.limits = limits.clone();
    }

    fn run(
        &mut self,
        task: &Task,
        on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
    ) -> Result<Completion, PipelineError> {
        match task {
            Task::Plan(req) => {
                let out = self.pipeline.plan(req, on_text)?;
                Ok(Completion {
                    generation: out.generation,
                    plan: out.plan,
                })
            }
            Task::Chat {
                conversation,
                options,
            } => {
                let generation = self.pipeline.run(conversation, options, None, on_text)?;
                let plan = self.parser.parse(&generation.text);
                Ok(Completion { generation, plan })
            }
            Task::Session(job) => Err(PipelineError::ServerFault(format!(
                "session step {} sent as a request",
                job.step.name()
            ))),
        }
    }

    fn session(
        &mut self,
        job: &SessionJob,
        on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
    ) -> Result<StepReport, PipelineError> {
        job.run(&self.pipeline, on_text)
    }
}
