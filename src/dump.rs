//! The `--dump FILE.safetensors` contract: inference commands record the tensors they computed under
//! fixed names (`input_ids`, `position_ids`, `rope_deltas`, `input_features`, `pixel_values`,
//! `image_grid_thw`, `pixel_values_videos`, `video_grid_thw`, `audio_embeds`, `image_embeds`,
//! `video_embeds`, `logits`, `generated_ids`) so that external tools can compare them with transformers.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

#[derive(Debug, thiserror::Error)]
pub enum DumpError {
    #[error("cannot write dump {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: candle_core::Error,
    },
    #[error("dump tensor {name}: {source}")]
    Tensor {
        name: String,
        #[source]
        source: candle_core::Error,
    },
}

/// Tensors collected during one inference, written at the end.
#[derive(Debug, Default)]
pub struct Dump {
    tensors: HashMap<String, Tensor>,
}

impl Dump {
    pub fn new() -> Self {
        Self::default()
    }

    /// Records a float tensor as f32 on the CPU (the contract's dtype for all float tensors).
    pub fn put_f32(&mut self, name: &str, t: &Tensor) -> Result<(), DumpError> {
        let t = t
            .to_dtype(DType::F32)
            .and_then(|t| t.to_device(&Device::Cpu))
            .map_err(|source| DumpError::Tensor {
                name: name.into(),
                source,
            })?;
        self.tensors.insert(name.to_string(), t);
        Ok(())
    }

    /// Records integers (ids, positions, grids) as i64 with the given shape.
    pub fn put_i64(
        &mut self,
        name: &str,
        values: &[i64],
        shape: &[usize],
    ) -> Result<(), DumpError> {
        let t = Tensor::from_slice(values, shape, &Device::Cpu).map_err(|source| {
            DumpError::Tensor {
                name: name.into(),
                source,
            }
        })?;
        self.tensors.insert(name.to_string(), t);
        Ok(())
    }

    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.tensors.get(name)
    }

    /// Names recorded so far, sorted.
    pub fn names(&self) -> Vec<&str> {
        let mut names: Vec<&str> = self.tensors.keys().map(String::as_str).collect();
        names.sort_unstable();
        names
    }

    pub fn save(&self, path: &Path) -> Result<(), DumpError> {
        candle_core::safetensors::save(&self.tensors, path).map_err(|source| DumpError::Write {
            path: path.to_path_buf(),
            source,
        })
    }
}
