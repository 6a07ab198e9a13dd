use std::path::PathBuf;

use crate::config::ConfigError;

const GIB: f64 = (1u64 << 30) as f64;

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
    #[error(
        "the weights need {:.2} GiB at {dtype:?} but {device} has {:.2} GiB free of {:.2} GiB \
         (try --dtype bf16, a smaller model, or a card with more memory)",
        *needed as f64 / GIB, *free as f64 / GIB, *total as f64 / GIB
    )]
    DoesNotFit {
        needed: u64,
        free: u64,
        total: u64,
        dtype: candle_core::DType,
        device: String,
    },
    #[error("LoRA adapter {path}: {message}")]
    Lora { path: PathBuf, message: String },
}
