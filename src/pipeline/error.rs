use std::path::PathBuf;

use crate::dump::DumpError;
use crate::prompt::tokenizer::TokenizerError;
use crate::weights::WeightsError;

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Load(#[from] WeightsError),
    /// No `--model` was given and the bundled model's directory is nowhere to be found.
    #[error("the built-in model echovla-mini is not installed (looked in: {searched}); pass --model DIR, or --model demo for the random-weights demo")]
    BuiltinModelMissing { searched: String },
    /// Building the model from its weights (a missing tensor, a shape).
    #[error("loading weights: {0}")]
    Model(#[from] crate::model::thinker::ThinkerError),
    /// The server's own fault, not the request's (a grammar that does not compile, a task sent to
    /// the wrong entry point): 500 and counted as a server error.
    #[error("server fault: {0}")]
    ServerFault(String),
    /// The plan parser's configuration (the server's, not the request's).
    #[error("plan parser: {0}")]
    PlanParser(#[from] crate::plan::PlanParserError),
    #[error(transparent)]
    Tokenizer(#[from] TokenizerError),
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("invalid request: {0}")]
    InvalidRequest(String),
    /// A request over one of its limits (media counts, total audio): the server's 413.
    #[error("{0}")]
    LimitExceeded(String),
    /// The token budget: prompt + max_new_tokens over the context.
    #[error("the prompt is {prompt_tokens} tokens; with max_new_tokens {max_new_tokens} it exceeds the context of {context_tokens} tokens (max_context_tokens)")]
    ContextTooLong {
        prompt_tokens: usize,
        max_new_tokens: usize,
        context_tokens: usize,
    },
    #[error(transparent)]
    Template(#[from] crate::prompt::text_template::TextTemplateError),
    /// A plan refused by its kinematic check (`--on-infeasible reject`).
    #[error(transparent)]
    InfeasiblePlan(crate::plan::kinematics::KinematicsError),
    #[error("model computation failed: {0}")]
    Compute(#[from] candle_core::Error),
    #[error(transparent)]
    Dump(#[from] DumpError),
    #[error(transparent)]
    Audio(#[from] crate::audio::wav::AudioError),
    #[error(transparent)]
    Resample(#[from] crate::audio::resample::ResampleError),
    #[error(transparent)]
    Features(#[from] crate::audio::mel::MelError),
    #[error(transparent)]
    Vision(#[from] crate::vision::VisionError),
    #[error(transparent)]
    Placeholder(#[from] crate::prompt::placeholders::PlaceholderError),
    #[error(transparent)]
    Rope(#[from] crate::model::rope::RopeError),
    #[error(transparent)]
    AudioEncoder(#[from] crate::model::audio_encoder::AudioEncoderError),
    #[error(transparent)]
    VisionEncoder(#[from] crate::model::vision_encoder::VisionEncoderError),
}

impl PipelineError {
    /// Whether the request was refused for its size (413 rather than 422).
    pub fn is_too_large(&self) -> bool {
        matches!(
            self,
            PipelineError::LimitExceeded(_) | PipelineError::ContextTooLong { .. }
        )
    }

    /// Whether the request itself was at fault (bad media, bad options) rather than the server.
    pub fn is_client_error(&self) -> bool {
        matches!(
            self,
            PipelineError::InvalidRequest(_)
                | PipelineError::LimitExceeded(_)
                | PipelineError::ContextTooLong { .. }
                | PipelineError::InfeasiblePlan(_)
                | PipelineError::Audio(_)
                | PipelineError::Resample(_)
                | PipelineError::Features(_)
                | PipelineError::Vision(_)
                | PipelineError::Placeholder(_)
                | PipelineError::Rope(_)
        )
    }
}
