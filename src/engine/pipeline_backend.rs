//! The real backend: a loaded [`Pipeline`]. Chat and plan requests arrive prepared
//! ([`Task::Prepared`]: the server's validation stage ran the pipeline's shared [`Preprocessor`]), so
//! the worker only runs the encoders and the decoder on them; a request that arrives unprepared is
//! the server's fault. Their text is parsed as a plan with the pipeline's frame and spacing.

use std::collections::HashMap;
use std::ops::ControlFlow;
use std::sync::Arc;

use super::backend::{Backend, Batcher, SequenceId, StepResult, StepToken};
use super::task::{Completion, Task};
use crate::generate::FinishReason;
use crate::pipeline::session::{SessionJob, StepReport};
use crate::pipeline::{
    Pipeline, PipelineError, Preprocessor, RequestLimits, Sequence, WAYPOINT_SPACING_S,
};
use crate::plan::PlanParser;

pub struct PipelineBackend {
    pipeline: Pipeline,
    sequences: HashMap<SequenceId, Sequence>,
}

impl PipelineBackend {
    pub fn new(pipeline: Pipeline) -> Result<Self, PipelineError> {
        // A frame or spacing the parser refuses is a startup error, not every request's.
        PlanParser::new(pipeline.plan_frame, WAYPOINT_SPACING_S)?;
        Ok(Self {
            pipeline,
            sequences: HashMap::new(),
        })
    }
}

/// The error of a chat or plan task that skipped the validation stage's preprocessing.
fn unprepared(task: &Task) -> PipelineError {
    let what = match task {
        Task::Chat { .. } => "a chat request",
        Task::Plan(_) => "a plan request",
        Task::Session(job) => {
            return PipelineError::ServerFault(format!(
                "session step {} sent as a request",
                job.step.name()
            ))
        }
        Task::Prepared(_) => "a prepared request",
    };
    PipelineError::ServerFault(format!(
        "{what} reached the model unprepared (preprocessing belongs to the validation stage)"
    ))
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
        self.pipeline.set_limits(limits.clone());
    }

    fn preprocessor(&self) -> Option<Arc<Preprocessor>> {
        Some(self.pipeline.preprocessor.clone())
    }

    fn run(
        &mut self,
        task: &Task,
        on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
    ) -> Result<Completion, PipelineError> {
        let Task::Prepared(req) = task else {
            return Err(unprepared(task));
        };
        let out = self.pipeline.complete(req, None, on_text)?;
        Ok(Completion {
            generation: out.generation,
            plan: out.plan,
        })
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
        let Task::Prepared(req) = task else {
            return Err(unprepared(task));
        };
        let sequence = self.pipeline.start_sequence(req)?;
        self.sequences.insert(id, sequence);
        Ok(())
    }

    fn kv_bytes(&self, id: SequenceId) -> usize {
        self.sequences
            .get(&id)
            .map_or(0, |s| s.max_tokens() * self.pipeline.kv_bytes_per_token())
    }

    fn step(
        &mut self,
        decode: &[SequenceId],
        prefill: Option<SequenceId>,
        chunk_tokens: usize,
    ) -> Result<StepResult, PipelineError> {
        // Take the sequences out for the step: the pipeline needs them all mutably at once.
        let mut taken: Vec<(SequenceId, Sequence)> = Vec::with_capacity(decode.len());
        for &id in decode {
            if let Some(seq) = self.sequences.remove(&id) {
                taken.push((id, seq));
            }
        }
        let mut prefilling = prefill.and_then(|id| self.sequences.remove(&id).map(|s| (id, s)));
        let mut refs: Vec<&mut Sequence> = taken.iter_mut().map(|(_, s)| s).collect();
        let result =
            self.pipeline
                .step(&mut refs, prefilling.as_mut().map(|(_, s)| s), chunk_tokens);
        let present: Vec<SequenceId> = taken.iter().map(|(id, _)| *id).collect();
        self.sequences.extend(taken);
        let prefill_present = prefilling.is_some();
        self.sequences.extend(prefilling);
        let outcome = result?;
        let mut by_id: HashMap<SequenceId, Result<StepToken, PipelineError>> = present
            .into_iter()
            .zip(outcome.tokens)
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
        let missing = |id: SequenceId| PipelineError::InvalidRequest(format!("no sequence {id}"));
        let tokens = decode
            .iter()
            .map(|&id| by_id.remove(&id).unwrap_or_else(|| Err(missing(id))))
            .collect();
        let prefilled = prefill.map(|id| match (prefill_present, outcome.prefill_done) {
            (false, _) => Err(missing(id)),
            (true, done) => done.unwrap_or(Ok(true)),
        });
        Ok(StepResult { tokens, prefilled })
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
        let out = self.pipeline.finish_sequence(seq, reason)?;
        Ok((
            Completion {
                generation: out.generation,
                plan: out.plan,
            },
            out.tail,
        ))
    }

    fn discard(&mut self, id: SequenceId) {
        self.sequences.remove(&id);
    }
}
