//! The real backend: a loaded [`Pipeline`] plus the plan parser configured for its output format.

use std::ops::ControlFlow;

use super::backend::Backend;
use super::task::{Completion, Task};
use crate::pipeline::request::{Conversation, MediaInput, PlanRequest, RequestOptions};
use crate::pipeline::{GenerateOutput, Pipeline, PipelineError};
use crate::plan::PlanParser;
use crate::prompt::conversation::{Message, Part};

pub struct PipelineBackend {
    pipeline: Pipeline,
    parser: PlanParser,
}

impl PipelineBackend {
    pub fn new(pipeline: Pipeline, parser: PlanParser) -> Self {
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
        let generation = match task {
            Task::Chat {
                conversation,
                options,
            } => run_conversation(&self.pipeline, conversation, options, on_text)?,
            Task::Plan(req) => run_conversation(
                &self.pipeline,
                &plan_conversation(req),
                &req.options,
                on_text,
            )?,
        };
        let plan = self.parser.parse(&generation.text);
        Ok(Completion { generation, plan })
    }
}

/// The user turn of a plan request: its prompt (or a default), system prompt when given.
fn plan_conversation(req: &PlanRequest) -> Conversation {
    let mut conversation = Vec::new();
    if let Some(system) = &req.system {
        conversation.push(Message::text("system", system.clone()));
    }
    let mut parts = Vec::new();
    if let Some(image) = &req.image {
        parts.push(Part::Image(MediaInput::Image(image.clone())));
    }
    if let Some(audio) = &req.audio {
        parts.push(Part::Audio(MediaInput::Audio(audio.clone())));
    }
    let prompt = req
        .prompt
        .clone()
        .unwrap_or_else(|| DEFAULT_PLAN_PROMPT.to_string());
    parts.push(Part::Text(prompt));
    conversation.push(Message {
        role: "user".into(),
        parts,
    });
    conversation
}

const DEFAULT_PLAN_PROMPT: &str =
    "Analyse the spoken command and its tone, then plan the ego vehicle's trajectory for the next 3 seconds.";

/// Text-only conversations through `generate_text`.
// TODO(lead): becomes `pipeline.run(conversation, options, None, on_text)` (and `Task::Plan`
// `pipeline.plan`) once the multimodal pipeline lands on main; until then media parts are refused.
fn run_conversation(
    pipeline: &Pipeline,
    conversation: &Conversation,
    options: &RequestOptions,
    on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
) -> Result<GenerateOutput, PipelineError> {
    let mut messages = Vec::with_capacity(conversation.len());
    for message in conversation {
        let mut parts = Vec::with_capacity(message.parts.len());
        for part in &message.parts {
            match part {
                Part::Text(t) => parts.push(Part::Text(t.clone())),
                _ => {
                    return Err(PipelineError::InvalidRequest(
                        "this build's pipeline runs text-only conversations".into(),
                    ))
                }
            }
        }
        messages.push(Message {
            role: message.role.clone(),
            parts,
        });
    }
    let ids = pipeline.text_prompt_ids(&messages)?;
    pipeline.generate_text(&ids, &options.generate, None, on_text)
}
