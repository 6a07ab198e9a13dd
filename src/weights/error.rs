use std::path::PathBuf;

use crate::config::ConfigError;

#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("model {model:?} is neither a directory nor a repo id in the local Hugging Face cache{}",
        searched.as_ref().map(|s| format!(" ({s})")).unwrap_or_default())]
    ModelNotFound {
        model: String,
        searched: Option<String>,
    },
    #[error("{what} not found: {path}")]
    MissingFile { path: PathBuf, what: &'static str },
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    BadFile { path: PathBuf, message: String },
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("unknown dtype {0:?} (expected f32, bf16 or f16)")]
    BadDtype(String),
    #[error("LoRA adapter {path}: {message}")]
    Lora { path: PathBuf, message: String },
}
