//! The checkpoint's tokenizer (`tokenizer.json`) and the ids of Omni's special tokens.
//!
//! Every special id is read from the checkpoint: the placeholder ids from `config.json`
//! (`audio_token_index`, `image_token_index`, …) and the rest by name from the tokenizer, with the
//! names taken from `tokenizer_config.json` (`image_token`, `audio_bos_token`, … as transformers'
//! Omni processor reads them) and the released names as fallback.

use std::path::{Path, PathBuf};

use crate::config::ThinkerConfig;

#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    #[error("tokenizer not found: {0} (the model directory needs tokenizer.json)")]
    Missing(PathBuf),
    #[error("cannot load tokenizer {path}: {message}")]
    Load { path: PathBuf, message: String },
    #[error("cannot read {path}: {message}")]
    Config { path: PathBuf, message: String },
    #[error("the tokenizer has no special token {name:?} ({role})")]
    MissingSpecial { name: String, role: &'static str },
    #[error(
        "config.json says {field} = {config_id} but the tokenizer has {name:?} = {tokenizer_id}"
    )]
    Inconsistent {
        field: &'static str,
        config_id: u32,
        name: String,
        tokenizer_id: u32,
    },
    #[error("tokenization failed: {0}")]
    Encode(String),
}

/// Ids of the tokens the prompt and the model rely on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpecialTokens {
    pub im_start: u32,
    pub im_end: u32,
    pub end_of_text: u32,
    pub audio_bos: u32,
    pub audio_eos: u32,
    pub audio_pad: u32,
    pub vision_bos: u32,
    pub vision_eos: u32,
    pub image_pad: u32,
    pub video_pad: u32,
}

/// The textual forms of the special tokens (needed to render the chat template).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpecialTokenNames {
    pub im_start: String,
    pub im_end: String,
    pub audio_bos: String,
    pub audio_eos: String,
    pub audio: String,
    pub vision_bos: String,
    pub vision_eos: String,
    pub image: String,
    pub video: String,
}

impl Default for SpecialTokenNames {
    fn default() -> Self {
        Self {
            im_start: "<|im_start|>".into(),
            im_end: "<|im_end|>".into(),
            audio_bos: "<|audio_bos|>".into(),
            audio_eos: "<|audio_eos|>".into(),
            audio: "<|AUDIO|>".into(),
            vision_bos: "<|vision_bos|>".into(),
            vision_eos: "<|vision_eos|>".into(),
            image: "<|IMAGE|>".into(),
            video: "<|VIDEO|>".into(),
        }
    }
}

#[derive(Clone)]
pub struct Tokenizer {
    inner: tokenizers::Tokenizer,
    pub names: SpecialTokenNames,
    pub special: SpecialTokens,
}

impl std::fmt::Debug for Tokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tokenizer")
            .field("special", &self.special)
            .finish()
    }
}

impl Tokenizer {
    /// Loads `tokenizer.json` (+ `tokenizer_config.json`) from a model directory and checks the special
    /// ids against `config.json`'s.
    pub fn from_model_dir(
        dir: &Path,
        config: Option<&ThinkerConfig>,
    ) -> Result<Self, TokenizerError> {
        let path = dir.join("tokenizer.json");
        if !path.is_file() {
            return Err(TokenizerError::Missing(path));
        }
        let inner = tokenizers::Tokenizer::from_file(&path).map_err(|e| TokenizerError::Load {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let names = read_token_names(&dir.join("tokenizer_config.json"))?;
        Self::new(inner, names, config)
    }

    /// Wraps a tokenizer built in memory (the demo model).
    pub fn new(
        inner: tokenizers::Tokenizer,
        names: SpecialTokenNames,
        config: Option<&ThinkerConfig>,
    ) -> Result<Self, TokenizerError> {
        let id = |name: &str, role: &'static str| {
            inner
                .token_to_id(name)
                .ok_or_else(|| TokenizerError::MissingSpecial {
                    name: name.to_string(),
                    role,
                })
        };
        let special = SpecialTokens {
            im_start: id(&names.im_start, "message start")?,
            im_end: id(&names.im_end, "message end")?,
            end_of_text: id("<|endoftext|>", "end of text / padding")?,
            audio_bos: id(&names.audio_bos, "audio start")?,
            audio_eos: id(&names.audio_eos, "audio end")?,
            audio_pad: id(&names.audio, "audio placeholder")?,
            vision_bos: id(&names.vision_bos, "vision start")?,
            vision_eos: id(&names.vision_eos, "vision end")?,
            image_pad: id(&names.image, "image placeholder")?,
            video_pad: id(&names.video, "video placeholder")?,
        };
        if let Some(cfg) = config {
            let checks: [(&'static str, u32, &str, u32); 6] = [
                (
                    "audio_token_index",
                    cfg.audio_token_index,
                    &names.audio,
                    special.audio_pad,
                ),
                (
                    "image_token_index",
                    cfg.image_token_index,
                    &names.image,
                    special.image_pad,
                ),
                (
                    "video_token_index",
                    cfg.video_token_index,
                    &names.video,
                    special.video_pad,
                ),
                (
                    "audio_start_token_id",
                    cfg.audio_start_token_id,
                    &names.audio_bos,
                    special.audio_bos,
                ),
                (
                    "audio_end_token_id",
                    cfg.audio_end_token_id,
                    &names.audio_eos,
                    special.audio_eos,
                ),
                (
                    "vision_start_token_id",
                    cfg.vision_start_token_id.unwrap_or(special.vision_bos),
                    &names.vision_bos,
                    special.vision_bos,
                ),
            ];
            for (field, config_id, name, tokenizer_id) in checks {
                if config_id != tokenizer_id {
                    return Err(TokenizerError::Inconsistent {
                        field,
                        config_id,
                        name: name.to_string(),
                        tokenizer_id,
                    });
                }
            }
        }
        Ok(Self {
            inner,
            names,
            special,
        })
    }

    /// Token ids of a rendered prompt (special tokens in the text are matched as added tokens).
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, TokenizerError> {
        let enc = self
            .inner
            .encode(text, true)
            .map_err(|e| TokenizerError::Encode(e.to_string()))?;
        Ok(enc.get_ids().to_vec())
    }

    /// Text of `ids`, special tokens skipped.
    pub fn decode(&self, ids: &[u32]) -> Result<String, TokenizerError> {
        self.inner
            .decode(ids, true)
            .map_err(|e| TokenizerError::Encode(e.to_string()))
    }

    pub fn token_to_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    pub fn id_to_token(&self, id: u32) -> Option<String> {
        self.inner.id_to_token(id)
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    pub fn inner(&self) -> &tokenizers::Tokenizer {
        &self.inner
    }
}

/// Token names from `tokenizer_config.json`: top-level `*_token` keys (transformers 5) or the
/// `extra_special_tokens` dict (4.57); the released names otherwise.
fn read_token_names(path: &Path) -> Result<SpecialTokenNames, TokenizerError> {
    let mut names = SpecialTokenNames::default();
    if !path.is_file() {
        return Ok(names);
    }
    let text = std::fs::read_to_string(path).map_err(|e| TokenizerError::Config {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| TokenizerError::Config {
            path: path.to_path_buf(),
            message: format!("invalid JSON: {e}"),
        })?;
    let lookup = |key: &str| -> Option<String> {
        let from = |v: &serde_json::Value| -> Option<String> {
            match v.get(key)? {
                serde_json::Value::String(s) => Some(s.clone()),
                // AddedToken serialised as an object.
                serde_json::Value::Object(o) => o.get("content")?.as_str().map(str::to_string),
                _ => None,
            }
        };
        from(&json).or_else(|| json.get("extra_special_tokens").and_then(from))
    };
    let fields: [(&str, &mut String); 7] = [
        ("audio_token", &mut names.audio),
        ("image_token", &mut names.image),
        ("video_token", &mut names.video),
        ("audio_bos_token", &mut names.audio_bos),
        ("audio_eos_token", &mut names.audio_eos),
        ("vision_bos_token", &mut names.vision_bos),
        ("vision_eos_token", &mut names.vision_eos),
    ];
    for (key, slot) in fields {
        if let Some(v) = lookup(key) {
            *slot = v;
        }
    }
    Ok(names)
}
