//! PEFT LoRA adapters (`adapter_config.json` + `adapter_model.safetensors`) merged into the weights at
//! load time: W' = W + s · B·A with s = lora_alpha / r (or / √r with rsLoRA), as peft's
//! `merge_and_unload`.
//!
//! Adapter keys are normalised to thinker-relative weight names whatever model peft wrapped: the full
//! Omni model (`base_model.model.thinker.model.layers…`), the thinker of transformers 4.5x
//! (`base_model.model.model.layers…`) or transformers 5's internal nesting
//! (`base_model.model.model.language_model.layers…`, `model.audio_tower…`, `model.visual…`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::Deserialize;

use super::WeightsError;

#[derive(Debug, Deserialize)]
struct AdapterConfig {
    r: usize,
    lora_alpha: f64,
    #[serde(default)]
    use_rslora: bool,
    #[serde(default)]
    use_dora: bool,
    #[serde(default)]
    fan_in_fan_out: bool,
    #[serde(default)]
    rank_pattern: HashMap<String, usize>,
    #[serde(default)]
    alpha_pattern: HashMap<String, f64>,
    #[serde(default)]
    peft_type: Option<String>,
}

struct LoraPair {
    a: Tensor,
    b: Tensor,
    scale: f64,
}

pub struct LoraAdapter {
    dir: PathBuf,
    /// thinker-relative weight name (`model.layers.0.self_attn.q_proj.weight`) → factors.
    pairs: HashMap<String, LoraPair>,
}

impl LoraAdapter {
    pub fn open(dir: &Path) -> Result<Self, WeightsError> {
        let err = |message: String| WeightsError::Lora {
            path: dir.to_path_buf(),
            message,
        };
        let config_path = dir.join("adapter_config.json");
        let text = std::fs::read_to_string(&config_path).map_err(|source| WeightsError::Io {
            path: config_path.clone(),
            source,
        })?;
        let config: AdapterConfig =
            serde_json::from_str(&text).map_err(|e| WeightsError::BadFile {
                path: config_path.clone(),
                message: format!("invalid adapter config: {e}"),
            })?;
        if let Some(kind) = &config.peft_type {
            if kind != "LORA" {
                return Err(err(format!(
                    "peft_type {kind} is not supported (only LORA)"
                )));
            }
        }
        if config.use_dora {
            return Err(err("DoRA adapters are not supported".into()));
        }
        if config.fan_in_fan_out {
            return Err(err(
                "fan_in_fan_out adapters (Conv1D layers) do not apply to this model".into(),
            ));
        }
        if config.r == 0 {
            return Err(err("r must be positive".into()));
        }
        let weights_path = dir.join("adapter_model.safetensors");
        if !weights_path.is_file() {
            return Err(WeightsError::MissingFile {
                path: weights_path,
                what: "LoRA weights",
            });
        }
        let tensors = candle_core::safetensors::load(&weights_path, &Device::Cpu).map_err(|e| {
            WeightsError::BadFile {
                path: weights_path.clone(),
                message: format!("not a valid safetensors file: {e}"),
            }
        })?;
        let mut a_parts = HashMap::new();
        let mut b_parts = HashMap::new();
        for (key, tensor) in tensors {
            let (module, which) = split_lora_key(&key).ok_or_else(|| {
                err(format!(
                    "tensor {key} in {} is not a LoRA A/B factor of a linear layer (unsupported)",
                    weights_path.display()
                ))
            })?;
            let module = normalise_module(module);
            match which {
                Factor::A => a_parts.insert(module, tensor),
                Factor::B => b_parts.insert(module, tensor),
            };
        }
        let mut pairs = HashMap::new();
        for (module, a) in a_parts {
            let b = b_parts
                .remove(&module)
                .ok_or_else(|| err(format!("{module}: lora_A without lora_B")))?;
            let r = pattern_value(&config.rank_pattern, &module).unwrap_or(config.r);
            let alpha = pattern_value(&config.alpha_pattern, &module).unwrap_or(config.lora_alpha);
            let scale = if config.use_rslora {
                alpha / (r as f64).sqrt()
            } else {
                alpha / r as f64
            };
            if a.dim(0).ok() != Some(r) || b.dim(1).ok() != Some(r) {
                return Err(err(format!(
                    "{module}: factor shapes {:?} / {:?} do not match rank {r}",
                    a.dims(),
                    b.dims()
                )));
            }
            pairs.insert(format!("{module}.weight"), LoraPair { a, b, scale });
        }
        if let Some(module) = b_parts.keys().next() {
            return Err(err(format!("{module}: lora_B without lora_A")));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            pairs,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The weights this adapter changes (thinker-relative names).
    pub fn target_weights(&self) -> impl Iterator<Item = &str> {
        self.pairs.keys().map(String::as_str)
    }

    /// s · B·A for the weight `name`, if the adapter touches it.
    pub fn delta(&self, name: &str, device: &Device) -> candle_core::Result<Option<Tensor>> {
        let Some(pair) = self.pairs.get(name) else {
            return Ok(None);
        };
        let a = pair
            .a
            .to_dtype(candle_core::DType::F32)?
            .to_device(device)?;
        let b = pair
            .b
            .to_dtype(candle_core::DType::F32)?
            .to_device(device)?;
        Ok(Some((b.matmul(&a)? * pair.scale)?))
    }
}

enum Factor {
    A,
    B,
}

/// `…q_proj.lora_A.weight` (or `.lora_A.default.weight`) → (`…q_proj`, A).
fn split_lora_key(key: &str) -> Option<(&str, Factor)> {
    for (marker, factor) in [(".lora_A.", Factor::A), (".lora_B.", Factor::B)] {
        if let Some(pos) = key.find(marker) {
            if key.ends_with(".weight") {
                return Some((&key[..pos], factor));
            }
        }
    }
    None
}

/// Module path relative to the thinker, in the released (checkpoint) naming.
fn normalise_module(module: &str) -> String {
    let mut m = module.strip_prefix("base_model.model.").unwrap_or(module);
    m = m.strip_prefix("thinker.").unwrap_or(m);
    for (internal, released) in [
        ("model.language_model.", "model."),
        ("model.audio_tower.", "audio_tower."),
        ("model.visual.", "visual."),
    ] {
        if let Some(rest) = m.strip_prefix(internal) {
            return format!("{released}{rest}");
        }
    }
    m.to_string()
}

/// peft matches pattern keys as a suffix on module-name boundaries.
fn pattern_value<T: Copy>(patterns: &HashMap<String, T>, module: &str) -> Option<T> {
    patterns
        .iter()
        .filter(|(k, _)| module == k.as_str() || module.ends_with(&format!(".{k}")))
        .max_by_key(|(k, _)| k.len())
        .map(|(_, v)| *v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_normalisation_covers_all_wrappings() {
        for key in [
            "base_model.model.thinker.model.layers.0.self_attn.q_proj",
            "base_model.model.model.layers.0.self_attn.q_proj",
            "base_model.model.model.language_model.layers.0.self_attn.q_proj",
        ] {
            assert_eq!(normalise_module(key), "model.layers.0.self_attn.q_proj");
        }
        assert_eq!(
            normalise_module("base_model.model.model.visual.blocks.1.attn.q"),
            "visual.blocks.1.attn.q"
        );
        assert_eq!(
            normalise_module("base_model.model.model.audio_tower.layers.0.fc1"),
            "audio_tower.layers.0.fc1"
        );
    }

    #[test]
    fn lora_key_split() {
        let (m, f) = split_lora_key("x.q_proj.lora_A.weight").unwrap();
        assert!(matches!(f, Factor::A) && m == "x.q_proj");
        let (m, f) = split_lora_key("x.q_proj.lora_B.default.weight").unwrap();
        assert!(matches!(f, Factor::B) && m == "x.q_proj");
        assert!(split_lora_key("x.q_proj.weight").is_none());
    }

    #[test]
    fn pattern_suffix_match() {
        let mut p = HashMap::new();
        p.insert("q_proj".to_string(), 8usize);
        p.insert("layers.0.self_attn.q_proj".to_string(), 2usize);
        assert_eq!(
            pattern_value(&p, "model.layers.0.self_attn.q_proj"),
            Some(2)
        );
        assert_eq!(
            pattern_value(&p, "model.layers.1.self_attn.q_proj"),
            Some(8)
        );
        assert_eq!(pattern_value(&p, "model.layers.1.self_attn.k_proj"), None);
    }
}
