//! The built-in demo model: a tiny Qwen2.5-Omni thinker with deterministic **random** weights and a
//! byte-level tokenizer, built in memory (no download, no files), so that `plan` and `serve` work on
//! a fresh machine. Its text is noise; with `--constrain cot` it is noise in the canonical plan format.

use candle_core::{DType, Device};
use serde_json::json;

use super::media::Processors;
use super::{Pipeline, PipelineError, Preprocessor};
use crate::audio::mel::{FeatureExtractorConfig, LogMelSpectrogram};
use crate::config::ModelConfig;
use crate::model::thinker::Thinker;
use crate::prompt::byte_level::byte_to_char;
use crate::prompt::tokenizer::{SpecialTokenNames, Tokenizer};
use crate::vision::{ImageProcessor, VideoProcessor};
use crate::weights::random::{DeviceRandomBackend, RandomBackend};

/// The model name every demo response carries.
pub const DEMO_MODEL_NAME: &str = "echovla-demo-random-weights";

/// Printed wherever the demo model answers.
pub const DEMO_NOTICE: &str = "echovla demo model: RANDOM weights, the output is meaningless (use --model for a real checkpoint)";

/// Omni's 22 added tokens (SPEC §3), placed after the 256 byte tokens.
const ADDED_TOKENS: [&str; 22] = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|AUDIO|>",
    "<|audio_bos|>",
    "<|audio_eos|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_bos|>",
    "<|vision_eos|>",
    "<|vision_pad|>",
    "<|IMAGE|>",
    "<|VIDEO|>",
    "<tool_call>",
    "</tool_call>",
    "<|fim_prefix|>",
    "<|fim_middle|>",
    "<|fim_suffix|>",
    "<|fim_pad|>",
    "<|repo_name|>",
    "<|file_sep|>",
];

const SEED: u64 = 20250301;

fn added_id(token: &str) -> u32 {
    256 + ADDED_TOKENS
        .iter()
        .position(|t| *t == token)
        .expect("the demo asks only for Omni's added tokens") as u32
}

/// A byte-level BPE with no merges: one token per byte, plus Omni's added tokens.
fn demo_tokenizer_json() -> serde_json::Value {
    let vocab: serde_json::Map<String, serde_json::Value> = (0..=255u8)
        .map(|b| (byte_to_char(b).to_string(), json!(b as u32)))
        .collect();
    let added: Vec<serde_json::Value> = ADDED_TOKENS
        .iter()
        .enumerate()
        .map(|(i, t)| {
            json!({"id": 256 + i, "content": t, "single_word": false, "lstrip": false, "rstrip": false,
                   "normalized": false, "special": i < 14})
        })
        .collect();
    json!({
        "version": "1.0", "truncation": null, "padding": null, "added_tokens": added,
        "normalizer": null,
        "pre_tokenizer": {"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": false, "use_regex": true},
        "post_processor": null,
        "decoder": {"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": false, "use_regex": true},
        "model": {"type": "BPE", "dropout": null, "unk_token": null, "continuing_subword_prefix": null,
                  "end_of_word_suffix": null, "fuse_unk": false, "byte_fallback": false, "ignore_merges": false,
                  "vocab": vocab, "merges": []}
    })
}

fn demo_config() -> serde_json::Value {
    json!({
        "model_type": "qwen2_5_omni_thinker",
        "audio_token_index": added_id("<|AUDIO|>"),
        "image_token_index": added_id("<|IMAGE|>"),
        "video_token_index": added_id("<|VIDEO|>"),
        "audio_start_token_id": added_id("<|audio_bos|>"),
        "audio_end_token_id": added_id("<|audio_eos|>"),
        "vision_start_token_id": added_id("<|vision_bos|>"),
        "vision_end_token_id": added_id("<|vision_eos|>"),
        "bos_token_id": added_id("<|im_start|>"),
        "eos_token_id": added_id("<|im_end|>"),
        "pad_token_id": added_id("<|endoftext|>"),
        "text_config": {
            "vocab_size": 256 + ADDED_TOKENS.len(), "hidden_size": 64, "intermediate_size": 128,
            "num_hidden_layers": 2, "num_attention_heads": 4, "num_key_value_heads": 2,
            "rope_parameters": {"rope_type": "default", "rope_theta": 1_000_000.0, "mrope_section": [2, 3, 3]}
        },
        "vision_config": {
            "depth": 2, "hidden_size": 32, "num_heads": 2, "intermediate_size": 64,
            "fullatt_block_indexes": [1], "out_hidden_size": 64
        },
        "audio_config": {
            "d_model": 32, "encoder_layers": 2, "encoder_attention_heads": 4, "encoder_ffn_dim": 64,
            "output_dim": 64
        }
    })
}

impl Pipeline {
    /// The built-in demo model (random weights; see the module docs).
    pub fn demo(device: &Device) -> Result<Self, PipelineError> {
        let invalid = |message: String| PipelineError::File {
            path: "<built-in demo>".into(),
            message,
        };
        let config =
            ModelConfig::from_json_str(&demo_config().to_string(), "<built-in demo config>")
                .map_err(|e| invalid(e.to_string()))?;
        let inner = tokenizers::Tokenizer::from_bytes(demo_tokenizer_json().to_string().as_bytes())
            .map_err(|e| invalid(format!("demo tokenizer: {e}")))?;
        let tokenizer = Tokenizer::new(inner, SpecialTokenNames::default(), Some(&config.thinker))?;
        // A small pixel budget keeps the random demo fast on a laptop CPU.
        let image = ImageProcessor::from_config(
            &json!({"min_pixels": 3136, "max_pixels": 200704}),
            "demo",
        )?;
        let video = VideoProcessor::from_config(
            &json!({"min_pixels": 3136, "max_pixels": 100352}),
            "demo",
        )?;
        let processors = Processors {
            mel: LogMelSpectrogram::new(FeatureExtractorConfig::omni()),
            image,
            video,
        };
        Self::with_random_weights(
            DEMO_MODEL_NAME,
            &config,
            tokenizer,
            processors,
            SEED,
            device,
        )
    }

    /// A pipeline on deterministic random weights (f32) of any config, with the given tokenizer and
    /// processors: the demo model, and mid-size models for benches. Has no checkpoint directory.
    pub fn with_random_weights(
        name: &str,
        config: &ModelConfig,
        tokenizer: Tokenizer,
        processors: Processors,
        seed: u64,
        device: &Device,
    ) -> Result<Self, PipelineError> {
        let vb = RandomBackend::var_builder(seed, DType::F32, device);
        Self::from_random_var_builder(name, config, tokenizer, processors, vb)
    }

    /// As [`Pipeline::with_random_weights`] at `dtype`, the weights drawn on the device itself
    /// ([`DeviceRandomBackend`]): a 3B-shaped model is built in seconds on a GPU where drawing on
    /// the host and copying would take minutes. Not reproducible on the CPU.
    pub fn with_device_random_weights(
        name: &str,
        config: &ModelConfig,
        tokenizer: Tokenizer,
        processors: Processors,
        seed: u64,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, PipelineError> {
        let vb = DeviceRandomBackend::var_builder(seed, dtype, device)?;
        let p = Self::from_random_var_builder(name, config, tokenizer, processors, vb)?;
        // Drawn on this thread's stream; other threads (the engine's worker) use their own.
        crate::device::synchronize(device)?;
        Ok(p)
    }

    fn from_random_var_builder(
        name: &str,
        config: &ModelConfig,
        tokenizer: Tokenizer,
        processors: Processors,
        vb: candle_nn::VarBuilder<'static>,
    ) -> Result<Self, PipelineError> {
        let (dtype, device) = (vb.dtype(), vb.device().clone());
        let thinker = Thinker::new(&config.thinker, vb)?;
        let eos_token_ids = vec![tokenizer.special.im_end];
        let preprocessor = Preprocessor::new(tokenizer, processors, &config.thinker);
        Ok(Self {
            name: name.to_string(),
            dir: None,
            constrain_cot_by_default: true,
            eos_token_ids,
            thinker,
            preprocessor: std::sync::Arc::new(preprocessor),
            device,
            dtype,
            plan_frame: Default::default(),
            plan_checks: Default::default(),
            prefix_cache: Default::default(),
            encoder_cache: Default::default(),
            grammar: Default::default(),
        })
    }

    /// Whether this is the random-weight demo model.
    pub fn is_demo(&self) -> bool {
        self.dir.is_none()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_device_argmax_step_picks_what_the_host_argmax_picks() {
        use crate::generate::Decoder;
        let p = Pipeline::demo(&Device::Cpu).unwrap();
        let ids = p
            .tokenizer()
            .encode("<|im_start|>user\nturn left<|im_end|>")
            .unwrap();
        let embeds = p.thinker.text.embed(&ids).unwrap();
        let positions = crate::model::text::Positions3::text(0, ids.len());
        let (mut host_cache, mut device_cache) =
            (p.thinker.text.new_cache(), p.thinker.text.new_cache());
        p.thinker
            .prefill(&embeds, &positions, &mut host_cache)
            .unwrap();
        p.thinker
            .prefill(&embeds, &positions, &mut device_cache)
            .unwrap();
        let mut host = p.thinker.decoder(&mut host_cache, 0);
        let mut device = p.thinker.decoder(&mut device_cache, 0);
        let (mut a, mut b) = (ids[ids.len() - 1], ids[ids.len() - 1]);
        for _ in 0..8 {
            a = crate::generate::sampling::argmax(&host.step(a).unwrap());
            b = device.step_argmax_on_device(b).unwrap();
            assert_eq!(a, b);
        }
    }

    #[test]
    fn demo_builds_and_is_deterministic() {
        let a = Pipeline::demo(&Device::Cpu).unwrap();
        let ids = a
            .tokenizer()
            .encode("<|im_start|>user\nturn left<|im_end|>")
            .unwrap();
        assert_eq!(ids[0], added_id("<|im_start|>"));
        assert_eq!(a.tokenizer().decode(&ids).unwrap(), "user\nturn left");
        let b = Pipeline::demo(&Device::Cpu).unwrap();
        let la = a
            .thinker
            .text
            .embed(&ids)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let lb = b
            .thinker
            .text
            .embed(&ids)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(la, lb);
    }
}
