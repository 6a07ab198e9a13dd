use std::path::PathBuf;

use crate::dump::DumpError;
use crate::prompt::tokenizer::TokenizerError;
use crate::weights::WeightsError;

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Load(#[from] WeightsError),
    #[error("loading weights: {0}")]
    Weights(String),
    #[error(transparent)]
    Tokenizer(#[from] TokenizerError),
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("invalid request: {0}")]
    InvalidRequest(String),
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
    /// Whether the request itself was at fault (bad media, bad options) rather than the server.
    pub fn is_client_error(&self) -> bool {
        matches!(
            self,
            PipelineError::InvalidRequest(_)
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
