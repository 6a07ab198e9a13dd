//! Model configuration: `config.json` of a Qwen2.5-Omni checkpoint (full model or thinker only).
//!
//! Mirrors transformers' `configuration_qwen2_5_omni.py`; defaults are that file's class defaults, so a
//! partial config parses the way transformers would parse it. Both rope layouts are accepted: the
//! released (4.5x) `rope_theta` + `rope_scaling.mrope_section`, and transformers 5's `rope_parameters`.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: unknown model_type {model_type:?} (expected \"qwen2_5_omni\" or \"qwen2_5_omni_thinker\")")]
    UnknownModelType { path: String, model_type: String },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
}

/// Which checkpoint layout a model directory holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum CheckpointKind {
    /// `Qwen2_5OmniForConditionalGeneration`: thinker + talker + token2wav, weights under `thinker.`.
    FullOmni,
    /// `Qwen2_5OmniThinkerForConditionalGeneration`: the thinker alone, weights at the top level.
    ThinkerOnly,
}

impl CheckpointKind {
    /// Prefix of the thinker's tensors in the safetensors files.
    pub fn weight_prefix(self) -> &'static str {
        match self {
            CheckpointKind::FullOmni => "thinker.",
            CheckpointKind::ThinkerOnly => "",
        }
    }
}

/// The parsed `config.json`.
#[derive(Debug, Clone)]
pub struct ModelConfig {
    pub kind: CheckpointKind,
    pub thinker: ThinkerConfig,
}

impl ModelConfig {
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_json_str(&text, &path.display().to_string())
    }

    /// Parses config JSON; `origin` names the source in error messages.
    pub fn from_json_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let json = |source| ConfigError::Json {
            path: origin.to_string(),
            source,
        };
        let value: Value = serde_json::from_str(text).map_err(json)?;
        let model_type = value
            .get("model_type")
            .and_then(Value::as_str)
            .unwrap_or_default()
            .to_string();
        let (kind, thinker_value) =
            match model_type.as_str() {
                "qwen2_5_omni" => {
                    let thinker = value.get("thinker_config").cloned().ok_or_else(|| {
                        ConfigError::Invalid {
                            path: origin.to_string(),
                            message: "model_type qwen2_5_omni but no thinker_config".into(),
                        }
                    })?;
                    (CheckpointKind::FullOmni, thinker)
                }
                "qwen2_5_omni_thinker" => (CheckpointKind::ThinkerOnly, value),
                _ => {
                    return Err(ConfigError::UnknownModelType {
                        path: origin.to_string(),
                        model_type,
                    })
                }
            };
        let mut thinker_value = thinker_value;
        normalise_old_vision_keys(&mut thinker_value);
        let thinker: ThinkerConfig = serde_json::from_value(thinker_value).map_err(json)?;
        thinker.validate().map_err(|message| ConfigError::Invalid {
            path: origin.to_string(),
            message,
        })?;
        Ok(Self { kind, thinker })
    }
}

/// Released files carry both `embed_dim` and `hidden_size` (and `in_chans` beside `in_channels`) in
/// `vision_config`; the new names win, the old ones fill in when alone.
fn normalise_old_vision_keys(thinker: &mut Value) {
    let Some(vision) = thinker
        .get_mut("vision_config")
        .and_then(Value::as_object_mut)
    else {
        return;
    };
    for (old, new) in [("embed_dim", "hidden_size"), ("in_chans", "in_channels")] {
        if let Some(v) = vision.remove(old) {
            vision.entry(new).or_insert(v);
        }
    }
}

/// `thinker_config`.
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct ThinkerConfig {
    pub text_config: TextConfig,
    #[serde(default)]
    pub vision_config: VisionConfig,
    #[serde(default)]
    pub audio_config: AudioConfig,
    #[serde(default = "defaults::audio_token_index")]
    pub audio_token_index: u32,
    #[serde(default = "defaults::image_token_index")]
    pub image_token_index: u32,
    #[serde(default = "defaults::video_token_index")]
    pub video_token_index: u32,
    #[serde(default = "defaults::audio_start_token_id")]
    pub audio_start_token_id: u32,
    #[serde(default = "defaults::audio_end_token_id")]
    pub audio_end_token_id: u32,
    /// Not a declared field in transformers 5, but `get_rope_index` reads it: it must be in the file.
    #[serde(default)]
    pub vision_start_token_id: Option<u32>,
    #[serde(default)]
    pub vision_end_token_id: Option<u32>,
    #[serde(default = "defaults::position_id_per_seconds")]
    pub position_id_per_seconds: u32,
    #[serde(default = "defaults::seconds_per_chunk")]
    pub seconds_per_chunk: u32,
    #[serde(default)]
    pub bos_token_id: Option<u32>,
    #[serde(default)]
    pub eos_token_id: Option<EosTokenIds>,
    #[serde(default)]
    pub pad_token_id: Option<u32>,
    #[serde(default)]
    pub tie_word_embeddings: bool,
}

impl ThinkerConfig {
    fn validate(&self) -> Result<(), String> {
        let t = &self.text_config;
        if t.num_attention_heads == 0 {
            return Err("text_config.num_attention_heads must be positive".into());
        }
        match t.explicit_head_dim {
            Some(0) => return Err("text_config.head_dim must be positive".into()),
            Some(_) => {}
            None if !t.hidden_size.is_multiple_of(t.num_attention_heads) => {
                return Err(format!(
                    "text_config.hidden_size {} is not a multiple of num_attention_heads {} (and there is no head_dim)",
                    t.hidden_size, t.num_attention_heads
                ));
            }
            None => {}
        }
        if !t.head_dim().is_multiple_of(2) {
            return Err(format!(
                "text_config head_dim {} is odd (rotate-half rope needs an even head_dim)",
                t.head_dim()
            ));
        }
        if t.num_key_value_heads == 0
            || !t.num_attention_heads.is_multiple_of(t.num_key_value_heads)
        {
            return Err(format!(
                "text_config.num_attention_heads {} is not a multiple of num_key_value_heads {}",
                t.num_attention_heads, t.num_key_value_heads
            ));
        }
        let half = t.head_dim() / 2;
        let sum: usize = t.rope.mrope_section.iter().sum();
        if sum != half {
            return Err(format!(
                "mrope_section {:?} sums to {sum}, expected head_dim/2 = {half}",
                t.rope.mrope_section
            ));
        }
        // One parser for every tower's activation, so that a name no tower can run is refused here,
        // at load, with its field.
        for (field, name) in [
            ("text_config.hidden_act", &t.hidden_act),
            ("vision_config.hidden_act", &self.vision_config.hidden_act),
            (
                "audio_config.activation_function",
                &self.audio_config.activation_function,
            ),
        ] {
            parse_activation(name).map_err(|e| format!("{field}: {e}"))?;
        }
        let v = &self.vision_config;
        if v.num_heads == 0 || !v.hidden_size.is_multiple_of(v.num_heads) {
            return Err(format!(
                "vision_config.hidden_size {} is not a multiple of num_heads {}",
                v.hidden_size, v.num_heads
            ));
        }
        for (field, value) in [
            ("patch_size", v.patch_size),
            ("spatial_merge_size", v.spatial_merge_size),
            ("temporal_patch_size", v.temporal_patch_size),
        ] {
            if value == 0 {
                return Err(format!("vision_config.{field} must be positive"));
            }
        }
        // `vision_utils.get_vision_window_index` divides by this many merged units (0 raises there).
        if v.window_size / v.spatial_merge_size / v.patch_size == 0 {
            return Err(format!(
                "vision_config.window_size {} is smaller than spatial_merge_size·patch_size = {}",
                v.window_size,
                v.spatial_merge_size * v.patch_size
            ));
        }
        let a = &self.audio_config;
        if a.encoder_attention_heads == 0 || !a.d_model.is_multiple_of(a.encoder_attention_heads) {
            return Err(format!(
                "audio_config.d_model {} is not a multiple of encoder_attention_heads {}",
                a.d_model, a.encoder_attention_heads
            ));
        }
        Ok(())
    }
}

/// An activation by its transformers `ACT2FN` name, for the ones with the same numerics in candle.
pub fn parse_activation(name: &str) -> Result<candle_nn::Activation, String> {
    use candle_nn::Activation as A;
    Ok(match name {
        "silu" | "swish" => A::Silu,
        // `GELUActivation`: the exact erf form.
        "gelu" => A::Gelu,
        // `NewGELUActivation` / `PytorchGELUTanh`: the tanh approximation.
        "gelu_new" | "gelu_pytorch_tanh" => A::NewGelu,
        "relu" => A::Relu,
        "relu2" => A::Relu2,
        "relu6" => A::Relu6,
        "sigmoid" => A::Sigmoid,
        "mish" => A::Mish,
        other => {
            return Err(format!(
                "activation {other:?} is not supported (silu, gelu, gelu_new, gelu_pytorch_tanh, relu, relu2, relu6, sigmoid, mish)"
            ))
        }
    })
}

/// `eos_token_id` may be one id or a list.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(untagged)]
pub enum EosTokenIds {
    One(u32),
    Many(Vec<u32>),
}

impl EosTokenIds {
    pub fn to_vec(&self) -> Vec<u32> {
        match self {
            EosTokenIds::One(id) => vec![*id],
            EosTokenIds::Many(ids) => ids.clone(),
        }
    }
}

/// Rotary parameters of the text decoder, normalised from either layout.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TextRope {
    pub rope_theta: f64,
    pub mrope_section: Vec<usize>,
}

/// `thinker_config.text_config` (a Qwen2 decoder).
#[derive(Debug, Clone, Serialize)]
pub struct TextConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub hidden_act: String,
    pub rms_norm_eps: f64,
    pub max_position_embeddings: usize,
    pub use_sliding_window: bool,
    pub rope: TextRope,
    /// transformers 4.57 reads this level; see `ThinkerConfig::tie_word_embeddings`.
    pub tie_word_embeddings: bool,
    /// `head_dim` when the file has one: not a declared field, but `Qwen2_5OmniAttention` and the
    /// rotary embedding read it with `getattr` before falling back to hidden_size / heads.
    #[serde(rename = "head_dim", skip_serializing_if = "Option::is_none")]
    pub explicit_head_dim: Option<usize>,
}

impl TextConfig {
    pub fn head_dim(&self) -> usize {
        self.explicit_head_dim
            .unwrap_or(self.hidden_size / self.num_attention_heads)
    }
}

#[derive(Deserialize)]
struct RawTextConfig {
    #[serde(default = "defaults::text_vocab_size")]
    vocab_size: usize,
    #[serde(default = "defaults::text_hidden_size")]
    hidden_size: usize,
    #[serde(default = "defaults::text_intermediate_size")]
    intermediate_size: usize,
    #[serde(default = "defaults::text_num_hidden_layers")]
    num_hidden_layers: usize,
    #[serde(default = "defaults::text_num_attention_heads")]
    num_attention_heads: usize,
    #[serde(default)]
    num_key_value_heads: Option<usize>,
    #[serde(default = "defaults::silu")]
    hidden_act: String,
    #[serde(default = "defaults::rms_norm_eps")]
    rms_norm_eps: f64,
    #[serde(default = "defaults::max_position_embeddings")]
    max_position_embeddings: usize,
    #[serde(default)]
    use_sliding_window: bool,
    #[serde(default)]
    rope_theta: Option<f64>,
    #[serde(default)]
    rope_scaling: Option<Value>,
    #[serde(default)]
    rope_parameters: Option<Value>,
    #[serde(default = "defaults::yes")]
    tie_word_embeddings: bool,
    #[serde(default)]
    head_dim: Option<usize>,
}

impl<'de> Deserialize<'de> for TextConfig {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let raw = RawTextConfig::deserialize(deserializer)?;
        let rope = text_rope(&raw).map_err(serde::de::Error::custom)?;
        Ok(TextConfig {
            vocab_size: raw.vocab_size,
            hidden_size: raw.hidden_size,
            intermediate_size: raw.intermediate_size,
            num_hidden_layers: raw.num_hidden_layers,
            num_attention_heads: raw.num_attention_heads,
            num_key_value_heads: raw.num_key_value_heads.unwrap_or(raw.num_attention_heads),
            hidden_act: raw.hidden_act,
            rms_norm_eps: raw.rms_norm_eps,
            max_position_embeddings: raw.max_position_embeddings,
            use_sliding_window: raw.use_sliding_window,
            rope,
            tie_word_embeddings: raw.tie_word_embeddings,
            explicit_head_dim: raw.head_dim,
        })
    }
}

/// `rope_parameters` (transformers 5) wins over `rope_theta` + `rope_scaling` (released files).
fn text_rope(raw: &RawTextConfig) -> Result<TextRope, String> {
    let source = raw.rope_parameters.as_ref().or(raw.rope_scaling.as_ref());
    let theta = raw
        .rope_parameters
        .as_ref()
        .and_then(|p| p.get("rope_theta"))
        .and_then(Value::as_f64)
        .or(raw.rope_theta)
        .unwrap_or(defaults::TEXT_ROPE_THETA);
    if let Some(kind) = source
        .and_then(|p| p.get("rope_type").or_else(|| p.get("type")))
        .and_then(Value::as_str)
    {
        if kind != "default" && kind != "mrope" {
            return Err(format!(
                "unsupported rope_type {kind:?} (only default mrope)"
            ));
        }
    }
    let mrope_section = match source.and_then(|p| p.get("mrope_section")) {
        Some(section) => serde_json::from_value::<Vec<usize>>(section.clone())
            .map_err(|e| format!("mrope_section: {e}"))?,
        None => vec![16, 24, 24],
    };
    Ok(TextRope {
        rope_theta: theta,
        mrope_section,
    })
}

/// `thinker_config.vision_config` (Qwen2.5-VL-style ViT with separate q/k/v).
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct VisionConfig {
    #[serde(default = "defaults::vision_depth")]
    pub depth: usize,
    #[serde(default = "defaults::vision_hidden_size")]
    pub hidden_size: usize,
    #[serde(default = "defaults::silu")]
    pub hidden_act: String,
    #[serde(default = "defaults::vision_intermediate_size")]
    pub intermediate_size: usize,
    #[serde(default = "defaults::vision_num_heads")]
    pub num_heads: usize,
    #[serde(default = "defaults::three")]
    pub in_channels: usize,
    #[serde(default = "defaults::patch_size")]
    pub patch_size: usize,
    #[serde(default = "defaults::two")]
    pub spatial_merge_size: usize,
    #[serde(default = "defaults::two")]
    pub temporal_patch_size: usize,
    #[serde(default = "defaults::window_size")]
    pub window_size: usize,
    #[serde(default = "defaults::out_hidden_size")]
    pub out_hidden_size: usize,
    #[serde(default = "defaults::fullatt_block_indexes")]
    pub fullatt_block_indexes: Vec<usize>,
    /// transformers 5 writes `{"rope_type": "axial", "rope_theta": 10000}`; released files have none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_parameters: Option<Value>,
}

impl Default for VisionConfig {
    fn default() -> Self {
        serde_json::from_value(Value::Object(Default::default()))
            .expect("an empty vision_config deserialises to the class defaults")
    }
}

impl VisionConfig {
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_heads
    }

    /// Base of the 2-D rotary embedding (10000 unless `rope_parameters` says otherwise).
    pub fn rope_theta(&self) -> f64 {
        self.rope_parameters
            .as_ref()
            .and_then(|p| p.get("rope_theta"))
            .and_then(Value::as_f64)
            .unwrap_or(10_000.0)
    }
}

/// `thinker_config.audio_config` (Whisper-style encoder).
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct AudioConfig {
    #[serde(default = "defaults::num_mel_bins")]
    pub num_mel_bins: usize,
    #[serde(default = "defaults::encoder_layers")]
    pub encoder_layers: usize,
    #[serde(default = "defaults::encoder_attention_heads")]
    pub encoder_attention_heads: usize,
    #[serde(default = "defaults::encoder_ffn_dim")]
    pub encoder_ffn_dim: usize,
    #[serde(default = "defaults::d_model")]
    pub d_model: usize,
    #[serde(default = "defaults::gelu")]
    pub activation_function: String,
    #[serde(default)]
    pub scale_embedding: bool,
    #[serde(default = "defaults::max_source_positions")]
    pub max_source_positions: usize,
    #[serde(default = "defaults::n_window")]
    pub n_window: usize,
    #[serde(default = "defaults::out_hidden_size")]
    pub output_dim: usize,
}

impl Default for AudioConfig {
    fn default() -> Self {
        serde_json::from_value(Value::Object(Default::default()))
            .expect("an empty audio_config deserialises to the class defaults")
    }
}

impl AudioConfig {
    pub fn head_dim(&self) -> usize {
        self.d_model / self.encoder_attention_heads
    }
}

/// Reads the processor settings: the flat `preprocessor_config.json` of released repos (feature extractor
/// and image processor in one object), or the nested `processor_config.json` that transformers 5 writes.
/// Returns `(feature_extractor, image_processor, video_processor)` sections; a missing section is an empty
/// object so that callers fall back to their defaults.
pub fn load_processor_sections(dir: &Path) -> Result<ProcessorSections, ConfigError> {
    let read = |path: &Path| -> Result<Value, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|source| ConfigError::Json {
            path: path.display().to_string(),
            source,
        })
    };
    let flat = dir.join("preprocessor_config.json");
    let nested = dir.join("processor_config.json");
    let empty = || Value::Object(Default::default());
    if flat.exists() {
        let v = read(&flat)?;
        let video = v.get("video_processor").cloned().unwrap_or_else(empty);
        return Ok(ProcessorSections {
            feature_extractor: v.clone(),
            image_processor: v,
            video_processor: video,
        });
    }
    if nested.exists() {
        let v = read(&nested)?;
        let section = |name: &str| v.get(name).cloned().unwrap_or_else(empty);
        return Ok(ProcessorSections {
            feature_extractor: section("feature_extractor"),
            image_processor: section("image_processor"),
            video_processor: section("video_processor"),
        });
    }
    Ok(ProcessorSections {
        feature_extractor: empty(),
        image_processor: empty(),
        video_processor: empty(),
    })
}

/// The raw JSON of each processor part; the audio and vision modules deserialise their own settings.
#[derive(Debug, Clone)]
pub struct ProcessorSections {
    pub feature_extractor: Value,
    pub image_processor: Value,
    pub video_processor: Value,
}

mod defaults {
    pub const TEXT_ROPE_THETA: f64 = 1_000_000.0;
    pub fn audio_token_index() -> u32 {
        151646
    }
    pub fn image_token_index() -> u32 {
        151655
    }
    pub fn video_token_index() -> u32 {
        151656
    }
    pub fn audio_start_token_id() -> u32 {
        151647
    }
    pub fn audio_end_token_id() -> u32 {
        151648
    }
    pub fn position_id_per_seconds() -> u32 {
        25
    }
    pub fn seconds_per_chunk() -> u32 {
        2
    }
    pub fn text_vocab_size() -> usize {
        152064
    }
    pub fn text_hidden_size() -> usize {
        3584
    }
    pub fn text_intermediate_size() -> usize {
        18944
    }
    pub fn text_num_hidden_layers() -> usize {
        28
    }
    pub fn text_num_attention_heads() -> usize {
        28
    }
    pub fn silu() -> String {
        "silu".into()
    }
    pub fn gelu() -> String {
        "gelu".into()
    }
    pub fn rms_norm_eps() -> f64 {
        1e-6
    }
    pub fn max_position_embeddings() -> usize {
        32768
    }
    pub fn yes() -> bool {
        true
    }
    pub fn vision_depth() -> usize {
        32
    }
    pub fn vision_hidden_size() -> usize {
        3584
    }
    pub fn vision_intermediate_size() -> usize {
        3420
    }
    pub fn vision_num_heads() -> usize {
        16
    }
    pub fn two() -> usize {
        2
    }
    pub fn three() -> usize {
        3
    }
    pub fn patch_size() -> usize {
        14
    }
    pub fn window_size() -> usize {
        112
    }
    pub fn out_hidden_size() -> usize {
        3584
    }
    pub fn fullatt_block_indexes() -> Vec<usize> {
        vec![7, 15, 23, 31]
    }
    pub fn num_mel_bins() -> usize {
        128
    }
    pub fn encoder_layers() -> usize {
        32
    }
    pub fn encoder_attention_heads() -> usize {
        20
    }
    pub fn encoder_ffn_dim() -> usize {
        5120
    }
    pub fn d_model() -> usize {
        1280
    }
    pub fn max_source_positions() -> usize {
        1500
    }
    pub fn n_window() -> usize {
        100
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn full(text_config: &str) -> String {
        format!(
            r#"{{"model_type":"qwen2_5_omni","thinker_config":{{"model_type":"qwen2_5_omni_thinker",
            "text_config":{text_config},"vision_config":{{"hidden_size":32,"num_heads":2}},
            "audio_config":{{"d_model":32,"encoder_attention_heads":4}}}}}}"#
        )
    }

    #[test]
    fn released_rope_layout() {
        let cfg = ModelConfig::from_json_str(
            &full(r#"{"hidden_size":64,"num_attention_heads":4,"num_key_value_heads":2,"rope_theta":10000.0,
            "rope_scaling":{"type":"default","rope_type":"default","mrope_section":[2,3,3]}}"#),
            "t",
        )
        .unwrap();
        assert_eq!(cfg.kind, CheckpointKind::FullOmni);
        let rope = &cfg.thinker.text_config.rope;
        assert_eq!(rope.rope_theta, 10000.0);
        assert_eq!(rope.mrope_section, vec![2, 3, 3]);
    }

    #[test]
    fn v5_rope_layout() {
        let cfg = ModelConfig::from_json_str(
            &full(
                r#"{"hidden_size":64,"num_attention_heads":4,
            "rope_parameters":{"rope_type":"default","rope_theta":500.0,"mrope_section":[4,2,2]}}"#,
            ),
            "t",
        )
        .unwrap();
        let t = &cfg.thinker.text_config;
        assert_eq!(t.rope.rope_theta, 500.0);
        assert_eq!(t.rope.mrope_section, vec![4, 2, 2]);
        assert_eq!(t.num_key_value_heads, 4);
    }

    #[test]
    fn bad_mrope_section_is_rejected() {
        let err = ModelConfig::from_json_str(
            &full(r#"{"hidden_size":64,"num_attention_heads":4,"rope_parameters":{"mrope_section":[1,1,1]}}"#),
            "cfg.json",
        )
        .unwrap_err();
        assert!(err.to_string().contains("mrope_section"), "{err}");
    }

    #[test]
    fn explicit_head_dim_wins_over_hidden_over_heads() {
        // transformers reads text_config.head_dim with getattr: 4 heads of 24 on a 64-wide stream.
        let cfg = ModelConfig::from_json_str(
            &full(
                r#"{"hidden_size":64,"num_attention_heads":4,"head_dim":24,
            "rope_parameters":{"rope_theta":1e6,"mrope_section":[4,4,4]}}"#,
            ),
            "t",
        )
        .unwrap();
        assert_eq!(cfg.thinker.text_config.head_dim(), 24);
        // No head_dim and hidden not divisible by heads: a clear error.
        let err = ModelConfig::from_json_str(
            &full(r#"{"hidden_size":66,"num_attention_heads":4,"rope_parameters":{"mrope_section":[4,4,4]}}"#),
            "cfg.json",
        )
        .unwrap_err();
        assert!(err.to_string().contains("head_dim"), "{err}");
    }

    #[test]
    fn vision_window_smaller_than_a_merged_unit_is_rejected() {
        let json = r#"{"model_type":"qwen2_5_omni_thinker",
            "text_config":{"hidden_size":64,"num_attention_heads":4,"rope_parameters":{"mrope_section":[2,3,3]}},
            "vision_config":{"hidden_size":32,"num_heads":2,"window_size":20},
            "audio_config":{"d_model":32,"encoder_attention_heads":4}}"#;
        let err = ModelConfig::from_json_str(json, "cfg.json").unwrap_err();
        assert!(err.to_string().contains("window_size 20"), "{err}");
        let zero = json.replace(r#""window_size":20"#, r#""spatial_merge_size":0"#);
        let err = ModelConfig::from_json_str(&zero, "cfg.json").unwrap_err();
        assert!(err.to_string().contains("spatial_merge_size"), "{err}");
    }

    #[test]
    fn unsupported_activation_names_the_field() {
        let err = ModelConfig::from_json_str(
            &full(
                r#"{"hidden_size":64,"num_attention_heads":4,"hidden_act":"quick_gelu",
            "rope_parameters":{"mrope_section":[2,3,3]}}"#,
            ),
            "cfg.json",
        )
        .unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("text_config.hidden_act") && msg.contains("quick_gelu"),
            "{msg}"
        );
    }

    #[test]
    fn the_audio_activation_is_checked_with_the_others() {
        // `swiglu` is a candle activation (so the audio tower's own parser took it) but no
        // transformers audio tower's: refused by the config check, naming the field.
        let json = full(
            r#"{"hidden_size":64,"num_attention_heads":4,"rope_parameters":{"mrope_section":[2,3,3]}}"#,
        )
        .replace(
            r#""encoder_attention_heads":4"#,
            r#""encoder_attention_heads":4,"activation_function":"swiglu""#,
        );
        let msg = ModelConfig::from_json_str(&json, "cfg.json")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("audio_config.activation_function") && msg.contains("swiglu"),
            "{msg}"
        );
    }

    #[test]
    fn unknown_model_type_names_it() {
        let err =
            ModelConfig::from_json_str(r#"{"model_type":"llama"}"#, "x/config.json").unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("llama") && msg.contains("x/config.json"),
            "{msg}"
        );
    }
}
