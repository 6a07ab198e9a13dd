//! A driving request end to end: camera image (or frames) + spoken command (+ ego state) → the
//! conversation with the default driving prompts (`models/prompts/`) → generation → the parsed
//! [`Plan`], with the paper's acoustic arousal of the command alongside the model's own emotion, the
//! inputs it was made from, and its kinematic check.

use std::ops::ControlFlow;

use serde::Serialize;

use super::driving_prompt::driving_user_text;
use super::request::{AudioInput, Conversation, MediaInput, PlanInputs, PlanRequest};
use super::{Finish, GenerateOutput, Pipeline, PipelineError, PreparedRequest};
use crate::audio::arousal::{acoustic_arousal, ArousalRanges};
use crate::audio::wav::AudioClip;
use crate::dump::Dump;
use crate::plan::ego::EgoState;
use crate::plan::kinematics;
use crate::plan::timing::PlanTiming;
use crate::plan::{Plan, PlanParser};
use crate::prompt::conversation::{Message, Part, PartKind};

/// The default system prompt of driving requests (it states the canonical output format).
pub const DRIVING_SYSTEM_PROMPT: &str = include_str!("../../models/prompts/driving_system.txt");
/// The default instruction of driving requests (the user text is `driving_user.jinja` around it).
pub const DRIVING_USER_PROMPT: &str = include_str!("../../models/prompts/driving_user.txt");

/// Waypoint spacing of the canonical format (nuScenes keyframes, 2 Hz).
pub const WAYPOINT_SPACING_S: f64 = 0.5;

#[derive(Debug, Clone, Serialize)]
pub struct PlanOutput {
    #[serde(flatten)]
    pub generation: GenerateOutput,
    pub plan: Plan,
}

impl Pipeline {
    /// Runs a driving request; `on_text` streams the chain of thought and may cancel.
    pub fn plan(
        &self,
        req: &PlanRequest,
        on_text: impl FnMut(&str) -> ControlFlow<()>,
    ) -> Result<PlanOutput, PipelineError> {
        self.plan_with_dump(req, None, on_text)
    }

    /// [`Pipeline::plan`] recording the dump contract's tensors.
    pub fn plan_with_dump(
        &self,
        req: &PlanRequest,
        dump: Option<&mut Dump>,
        on_text: impl FnMut(&str) -> ControlFlow<()>,
    ) -> Result<PlanOutput, PipelineError> {
        let prepared = self.preprocessor.prepare_plan(req)?;
        self.complete(&prepared, dump, on_text)
    }

    /// Runs a prepared request to its plan.
    pub fn complete(
        &self,
        req: &PreparedRequest,
        dump: Option<&mut Dump>,
        on_text: impl FnMut(&str) -> ControlFlow<()>,
    ) -> Result<PlanOutput, PipelineError> {
        let generation = self.generate(&req.prompt, &req.options, dump, on_text)?;
        self.finish_request(generation, &req.finish)
    }

    /// What a request's generation is turned into: a driving request's plan ([`Pipeline::finish_plan`]),
    /// or a chat's text parsed as a plan and checked from its `ego` extension.
    pub(crate) fn finish_request(
        &self,
        generation: GenerateOutput,
        finish: &Finish,
    ) -> Result<PlanOutput, PipelineError> {
        match finish {
            Finish::Plan { audio, inputs } => self.finish_plan(
                generation,
                audio.as_ref().map(|(clip, origin)| (clip, origin.as_str())),
                inputs,
            ),
            Finish::Chat { ego } => {
                let parser = PlanParser::new(self.plan_frame, WAYPOINT_SPACING_S)?;
                let mut plan = parser.parse(&generation.text);
                plan.ego = ego.clone();
                self.check_plan(&mut plan, ego.as_ref())?;
                Ok(PlanOutput { generation, plan })
            }
        }
    }

    /// The plan parsed from a generation, with the acoustic arousal of the command's samples (at
    /// their own rate; `origin` names them in the warning when the arousal cannot be computed), the
    /// inputs it was made from, and its kinematic check ([`kinematics::apply`]: under
    /// `--on-infeasible reject` an infeasible plan is an error).
    pub(crate) fn finish_plan(
        &self,
        generation: GenerateOutput,
        audio: Option<(&AudioClip, &str)>,
        inputs: &PlanInputs,
    ) -> Result<PlanOutput, PipelineError> {
        let parser = PlanParser::new(self.plan_frame, WAYPOINT_SPACING_S)?;
        let mut plan = parser.parse(&generation.text);
        plan.ego = inputs.ego.clone();
        plan.timing = Some(PlanTiming::new(
            inputs.times,
            audio.map(|(clip, _)| clip.duration_s()),
        ));
        self.check_plan(&mut plan, inputs.ego.as_ref())?;
        if let Some((clip, origin)) = audio {
            match acoustic_arousal(
                &clip.samples,
                clip.sample_rate_hz,
                &ArousalRanges::default(),
                origin,
            ) {
                Ok(report) => plan.acoustic_arousal = Some(report),
                Err(e) => plan
                    .warnings
                    .push(format!("acoustic arousal unavailable: {e}")),
            }
        }
        Ok(PlanOutput { generation, plan })
    }

    /// The kinematic check of a parsed plan from `ego` (at rest when `None`), by this pipeline's
    /// limits and policy.
    pub fn check_plan(&self, plan: &mut Plan, ego: Option<&EgoState>) -> Result<(), PipelineError> {
        kinematics::apply(plan, ego, &self.plan_checks).map_err(PipelineError::InfeasiblePlan)
    }
}

/// The conversation of a driving request: system prompt, then the user turn's parts in the
/// requested order (image or video, audio, text by default).
pub(crate) fn plan_conversation(
    req: &PlanRequest,
    audio: Option<AudioClip>,
) -> Result<Conversation, PipelineError> {
    let visual = match (&req.image, req.frames.is_empty()) {
        (Some(_), false) => {
            return Err(PipelineError::InvalidRequest(
                "give either an image or frames, not both".into(),
            ))
        }
        (Some(image), true) => Some(Part::Image(MediaInput::Image(image.clone()))),
        (None, false) => Some(Part::Video(MediaInput::Video {
            frames: req.frames.clone(),
            fps: req.fps.unwrap_or(crate::vision::video::DEFAULT_FPS),
            audio_track: None,
        })),
        (None, true) => None,
    };
    let audio = audio.map(|clip| Part::Audio(MediaInput::Audio(AudioInput::Samples(clip))));
    let text = Part::Text(driving_user_text(
        req.prompt.as_deref(),
        req.inputs.ego.as_ref(),
    )?);
    let order = req
        .order
        .clone()
        .unwrap_or_else(|| vec![PartKind::Image, PartKind::Audio, PartKind::Text]);
    let mut slots = [visual, audio, Some(text)];
    let mut parts = Vec::new();
    for kind in order {
        let slot = match kind {
            PartKind::Image | PartKind::Video => 0,
            PartKind::Audio => 1,
            PartKind::Text => 2,
        };
        if let Some(part) = slots[slot].take() {
            parts.push(part);
        }
    }
    // Parts the order did not name keep their default place at the end.
    parts.extend(slots.into_iter().flatten());
    let system = req
        .system
        .clone()
        .unwrap_or_else(|| DRIVING_SYSTEM_PROMPT.trim_end().to_string());
    Ok(vec![
        Message::text("system", system),
        Message {
            role: "user".into(),
            parts,
        },
    ])
}

pub(crate) fn origin(audio: &AudioInput) -> String {
    match audio {
        AudioInput::Wav(m) | AudioInput::Pcm { media: m, .. } => m.origin.clone(),
        AudioInput::Samples(_) => "audio".into(),
    }
}
