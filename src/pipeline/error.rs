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
    #[error("model computation failed: {0}")]
    Compute(#[from] candle_core::Error),
    #[error(transparent)]
    Dump(#[from] DumpError),
}
