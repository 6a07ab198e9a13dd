//! The real backend: a loaded [`Pipeline`] plus the plan parser configured for its output format.

use std::ops::ControlFlow;

use super::backend::Backend;
use super::task::{Completion, Task};
use crate::pipeline::request::{Conversation, MediaInput, PlanRequest};
use crate::pipeline::{Pipeline, PipelineError};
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
        // TODO(lead): `Task::Plan` becomes `self.pipeline.plan(req, on_text)` (driving prompt,
        // acoustic arousal) once `Pipeline::plan` is on main; until then the request's own parts run
        // through `Pipeline::run` and the text is parsed here.
        let built;
        let (conversation, options) = match task {
            Task::Chat {
                conversation,
                options,
            } => (conversation, options),
            Task::Plan(req) => {
                built = plan_conversation(req);
                (&built, &req.options)
            }
        };
        let generation = self.pipeline.run(conversation, options, None, on_text)?;
        let plan = self.parser.parse(&generation.text);
        Ok(Completion { generation, plan })
    }
}

/// Default frame rate of `frame` parts, as Qwen2.5-Omni's video processor samples (2 fps).
const DEFAULT_FPS: f64 = 2.0;

/// A plan request as a conversation: optional system prompt, then the user turn with the camera
/// (image or frames), the spoken command and the text, in that order.
fn plan_conversation(req: &PlanRequest) -> Conversation {
    let mut conversation = Vec::new();
    if let Some(system) = &req.system {
        conversation.push(Message::text("system", system.clone()));
    }
    let mut parts = Vec::new();
    if let Some(image) = &req.image {
        parts.push(Part::Image(MediaInput::Image(image.clone())));
    }
    if !req.frames.is_empty() {
        parts.push(Part::Video(MediaInput::Video {
            frames: req.frames.clone(),
            fps: req.fps.unwrap_or(DEFAULT_FPS),
            audio_track: None,
        }));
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
    "Analyse the spoken command and how it sounds, infer the user's emotion, \
then plan the ego vehicle's trajectory for the next 3 seconds.";
