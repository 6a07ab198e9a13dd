//! The real backend: a loaded [`Pipeline`]. Plan tasks go through [`Pipeline::plan`] (driving
//! prompts, acoustic arousal); chat tasks through [`Pipeline::run`], their text parsed as a plan with
//! the same frame and spacing.

use std::ops::ControlFlow;

use std::collections::HashMap;

use super::backend::{Backend, Batcher, SequenceId, StepToken};
use super::task::{Completion, Task};
use crate::generate::FinishReason;
use crate::pipeline::session::{SessionJob, StepReport};
use crate::pipeline::{Pipeline, PipelineError, RequestLimits, Sequence, WAYPOINT_SPACING_S};
use crate::plan::ego::EgoState;
use crate::plan::PlanParser;

pub struct PipelineBackend {
    pipeline: Pipeline,
    parser: PlanParser,
    sequences: HashMap<SequenceId, Sequence>,
    /// The ego state of each chat sequence (a plan request's travels in its sequence).
    chat_ego: HashMap<SequenceId, Option<EgoState>>,
}

impl PipelineBackend {
    pub fn new(pipeline: Pipeline) -> Result<Self, PipelineError> {
        let parser = PlanParser::new(pipeline.plan_frame, WAYPOINT_SPACING_S)?;
        Ok(Self {
            pipeline,
            parser,
            sequences: HashMap::new(),
            chat_ego: HashMap::new(),
        })
    }
}

impl Backend for PipelineBackend {
    fn model_name(&self) -> String {
        self.pipeline.name.clone()
    }

    fn batcher(&mut self) -> Option<&mut dyn Batcher> {
        Some(self)
    }

    fn prefix_cache_stats(&self) -> Option<crate::pipeline::prefix_cache::PrefixCacheStats> {
        self.pipeline
            .prefix_cache
            .is_enabled()
            .then(|| self.pipeline.prefix_cache.stats())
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
                ego,
            } => {
                let generation = self.pipeline.run(conversation, options, None, on_text)?;
                let mut plan = self.parser.parse(&generation.text);
                plan.ego = ego.clone();
                self.pipeline.check_plan(&mut plan, ego.as_ref())?;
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

impl Batcher for PipelineBackend {
    fn start(&mut self, id: SequenceId, task: &Task) -> Result<(), PipelineError> {
        let sequence = match task {
            Task::Plan(req) => self.pipeline.start_plan(req)?,
            Task::Chat {
                conversation,
                options,
                ego,
            } => {
                let sequence = self.pipeline.start_chat(conversation, options)?;
                self.chat_ego.insert(id, ego.clone());
                sequence
            }
            Task::Session(job) => {
                return Err(PipelineError::InvalidRequest(format!(
                    "session step {} sent as a sequence",
                    job.step.name()
                )))
            }
        };
        self.sequences.insert(id, sequence);
        Ok(())
    }

    fn kv_bytes(&self, id: SequenceId) -> usize {
        self.sequences
            .get(&id)
            .map_or(0, |s| s.max_tokens() * self.pipeline.kv_bytes_per_token())
    }

    fn prefill(&mut self, id: SequenceId) -> Result<bool, PipelineError> {
        let pipeline = &self.pipeline;
        let seq = self
            .sequences
            .get_mut(&id)
            .ok_or_else(|| PipelineError::InvalidRequest(format!("no sequence {id}")))?;
        pipeline.prefill_step(seq)
    }

    fn decode(
        &mut self,
        ids: &[SequenceId],
    ) -> Result<Vec<Result<StepToken, PipelineError>>, PipelineError> {
        // Take the sequences out for the step: the pipeline needs them all mutably at once.
        let mut taken: Vec<(SequenceId, Sequence)> = Vec::with_capacity(ids.len());
        for &id in ids {
            if let Some(seq) = self.sequences.remove(&id) {
                taken.push((id, seq));
            }
        }
        let mut refs: Vec<&mut Sequence> = taken.iter_mut().map(|(_, s)| s).collect();
        let result = self.pipeline.decode_step(&mut refs);
        let present: Vec<SequenceId> = taken.iter().map(|(id, _)| *id).collect();
        self.sequences.extend(taken);
        let steps = result?;
        let mut by_id: HashMap<SequenceId, Result<StepToken, PipelineError>> = present
            .into_iter()
            .zip(steps)
            .map(|(id, r)| {
                (
                    id,
                    r.map(|s| StepToken {
                        delta: s.delta,
                        finish: s.finish,
                    }),
                )
            })
            .collect();
        Ok(ids
            .iter()
            .map(|id| {
                by_id.remove(id).unwrap_or_else(|| {
                    Err(PipelineError::InvalidRequest(format!("no sequence {id}")))
                })
            })
            .collect())
    }

    fn finish(
        &mut self,
        id: SequenceId,
        reason: FinishReason,
    ) -> Result<(Completion, String), PipelineError> {
        let seq = self
            .sequences
            .remove(&id)
            .ok_or_else(|| PipelineError::InvalidRequest(format!("no sequence {id}")))?;
        let ego = self.chat_ego.remove(&id).flatten();
        let out = self.pipeline.finish_sequence(seq, reason)?;
        let plan = match out.plan {
            Some(plan) => plan,
            None => {
                let mut plan = self.parser.parse(&out.generation.text);
                plan.ego = ego.clone();
                self.pipeline.check_plan(&mut plan, ego.as_ref())?;
                plan
            }
        };
        Ok((
            Completion {
                generation: out.generation,
                plan,
            },
            out.tail,
        ))
    }

    fn discard(&mut self, id: SequenceId) {
        self.sequences.remove(&id);
        self.chat_ego.remove(&id);
    }
}
