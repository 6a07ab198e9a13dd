//! Checkpoint loading: model directory resolution (local or the offline HF cache), memory-mapped
//! safetensors shards, the thinker prefix, LoRA merging and weight inspection.

mod backend;
mod error;
pub mod hf_cache;
pub mod inspect;
pub mod lora;
pub mod random;
mod shards;

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::VarBuilder;

pub use backend::CheckpointBackend;
pub use error::WeightsError;
pub use shards::Shards;

use crate::config::ModelConfig;

/// Parses `--dtype` (`f32`, `bf16`, `f16`).
pub fn parse_dtype(s: &str) -> Result<DType, WeightsError> {
    match s.to_ascii_lowercase().as_str() {
        "f32" | "float32" => Ok(DType::F32),
        "bf16" | "bfloat16" => Ok(DType::BF16),
        "f16" | "float16" | "half" => Ok(DType::F16),
        other => Err(WeightsError::BadDtype(other.to_string())),
    }
}

/// f32 on CPU (candle has no bf16 CPU GEMM), bf16 on CUDA.
pub fn default_dtype(device: &Device) -> DType {
    if device.is_cpu() {
        DType::F32
    } else {
        DType::BF16
    }
}

/// An opened checkpoint: its config and a `VarBuilder` rooted at the thinker's prefix.
pub struct Checkpoint {
    pub dir: PathBuf,
    pub config: ModelConfig,
    pub dtype: DType,
    pub device: Device,
    backend: std::sync::Arc<CheckpointBackend>,
}

impl std::fmt::Debug for Checkpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Checkpoint")
            .field("dir", &self.dir)
            .field("kind", &self.config.kind)
            .field("dtype", &self.dtype)
            .finish()
    }
}

/// How to open a checkpoint.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    pub dtype: Option<DType>,
    /// The decoder's matrices in GGML blocks (`--quant`), converted as they are read.
    pub quant: Option<crate::model::quant::Quant>,
    /// A PEFT LoRA adapter directory to merge into the weights.
    pub lora: Option<PathBuf>,
    /// Show a progress bar while tensors are read (off for tests and small models).
    pub progress: bool,
}

impl Checkpoint {
    /// Opens a model directory, or a Hugging Face repo id present in the local cache.
    pub fn open(model: &str, device: &Device, opts: &LoadOptions) -> Result<Self, WeightsError> {
        let dir = resolve_model(model)?;
        let config_path = dir.join("config.json");
        if !config_path.is_file() {
            return Err(WeightsError::MissingFile {
                path: config_path,
                what: "model config",
            });
        }
        let config = ModelConfig::from_file(&config_path)?;
        let shards = Shards::open(&dir)?;
        let lora = match &opts.lora {
            Some(adapter) => Some(lora::LoraAdapter::open(adapter)?),
            None => None,
        };
        let dtype = opts.dtype.unwrap_or_else(|| default_dtype(device));
        check_fits(&shards, config.kind.weight_prefix(), dtype, device)?;
        let backend = CheckpointBackend::new(
            shards,
            config.kind.weight_prefix().to_string(),
            lora,
            opts.progress,
        );
        Ok(Self {
            dir,
            config,
            dtype,
            device: device.clone(),
            backend: std::sync::Arc::new(backend),
        })
    }

    /// A `VarBuilder` whose root is the thinker (`model.*`, `lm_head`, `audio_tower.*`, `visual.*`).
    pub fn var_builder(&self) -> VarBuilder<'static> {
        VarBuilder::from_backend(
            Box::new(backend::SharedBackend(self.backend.clone())),
            self.dtype,
            self.device.clone(),
        )
    }

    /// Whether the thinker has a tensor (relative to the thinker root).
    pub fn has_tensor(&self, name: &str) -> bool {
        self.backend.contains(name)
    }

    /// LoRA tensors that matched no weight the model read: a sign of a wrong adapter.
    pub fn finish_loading(&self) -> Result<(), WeightsError> {
        self.backend.finish()
    }

    pub fn shards(&self) -> &Shards {
        self.backend.shards()
    }
}

/// Bytes of the thinker's tensors (those under `prefix`) once converted to `dtype`: what the
/// weights occupy on the device (float tensors take `dtype`'s size, others keep their own).
pub fn thinker_bytes(shards: &Shards, prefix: &str, dtype: DType) -> u64 {
    shards
        .infos()
        .into_iter()
        .filter(|(name, _)| name.starts_with(prefix))
        .map(|(_, info)| {
            let n: usize = info.shape.iter().product();
            let size = if shards::is_float(info.dtype) {
                dtype.size_in_bytes()
            } else {
                info.dtype.bitsize().div_ceil(8)
            };
            (n * size) as u64
        })
        .sum()
}

/// On a GPU, refuses a checkpoint whose weights at `dtype` exceed the card's free memory (a clear
/// error instead of an allocation failure halfway through the load). The CPU is not checked: there
/// the shards are memory-mapped and the OS pages them.
fn check_fits(
    shards: &Shards,
    prefix: &str,
    dtype: DType,
    device: &Device,
) -> Result<(), WeightsError> {
    let Some((free, total)) = crate::device::memory_info(device) else {
        return Ok(());
    };
    let needed = thinker_bytes(shards, prefix, dtype);
    if needed > free as u64 {
        return Err(WeightsError::DoesNotFit {
            needed,
            free: free as u64,
            total: total as u64,
            dtype,
            device: crate::device::name(device),
        });
    }
    Ok(())
}

/// A local directory, or an `org/name` repo id resolved in the offline HF cache.
pub fn resolve_model(model: &str) -> Result<PathBuf, WeightsError> {
    let path = Path::new(model);
    if path.is_dir() {
        return Ok(path.to_path_buf());
    }
    if let Some(dir) = hf_cache::resolve_repo(model)? {
        return Ok(dir);
    }
    Err(WeightsError::ModelNotFound {
        model: model.to_string(),
        searched: hf_cache::hub_dir().map(|d| d.display().to_string()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny_omni() -> Shards {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/models/tiny-omni");
        Shards::open(&dir).expect("the tiny-omni fixture opens")
    }

    #[test]
    fn thinker_bytes_count_the_thinker_at_the_chosen_dtype() {
        let shards = tiny_omni();
        let f32_bytes = thinker_bytes(&shards, "thinker.", DType::F32);
        let bf16_bytes = thinker_bytes(&shards, "thinker.", DType::BF16);
        assert!(f32_bytes > 0);
        assert_eq!(
            f32_bytes,
            2 * bf16_bytes,
            "every thinker tensor of the fixture is a float"
        );
        // The whole checkpoint (talker, token2wav) is more than the thinker the model reads.
        assert!(thinker_bytes(&shards, "", DType::F32) > f32_bytes);
        // The CPU is never refused: its shards are memory-mapped.
        assert!(check_fits(&shards, "thinker.", DType::F32, &Device::Cpu).is_ok());
    }

    #[test]
    fn the_fit_error_names_sizes_dtype_and_device() {
        let e = WeightsError::DoesNotFit {
            needed: 9 << 30,
            free: 7 << 30,
            total: 8 << 30,
            dtype: DType::F32,
            device: "NVIDIA GeForce RTX 3090".into(),
        };
        let msg = e.to_string();
        for part in [
            "9.00 GiB",
            "F32",
            "RTX 3090",
            "7.00 GiB free of 8.00 GiB",
            "--dtype bf16",
        ] {
            assert!(msg.contains(part), "{part:?} missing from {msg:?}");
        }
    }
}
