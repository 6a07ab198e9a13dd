//! The `VarBuilder` backend of a checkpoint: thinker prefix, typed errors naming file and tensor,
//! dtype conversion, LoRA merging and a progress bar over the bytes read.

use std::collections::HashSet;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use indicatif::{ProgressBar, ProgressStyle};

use super::lora::LoraAdapter;
use super::shards::{is_float, Shards};
use super::WeightsError;

pub struct CheckpointBackend {
    shards: Shards,
    prefix: String,
    lora: Option<LoraAdapter>,
    merged: Mutex<HashSet<String>>,
    progress: ProgressBar,
}

impl CheckpointBackend {
    pub fn new(shards: Shards, prefix: String, lora: Option<LoraAdapter>, progress: bool) -> Self {
        let bar = if progress {
            let total: u64 = shards
                .infos()
                .iter()
                .filter(|(name, _)| name.starts_with(&prefix))
                .map(|(_, info)| {
                    info.shape.iter().product::<usize>() as u64 * info.dtype.bitsize() as u64 / 8
                })
                .sum();
            let bar = ProgressBar::new(total);
            bar.set_style(
                ProgressStyle::with_template(
                    "loading weights {bar:40} {bytes}/{total_bytes} {eta}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            bar
        } else {
            ProgressBar::hidden()
        };
        Self {
            shards,
            prefix,
            lora,
            merged: Mutex::new(HashSet::new()),
            progress: bar,
        }
    }

    pub fn shards(&self) -> &Shards {
        &self.shards
    }

    pub fn contains(&self, name: &str) -> bool {
        self.shards.contains(&format!("{}{name}", self.prefix))
    }

    /// Ends the progress bar; an adapter module that matched no loaded weight is an error.
    pub fn finish(&self) -> Result<(), WeightsError> {
        self.progress.finish_and_clear();
        let Some(lora) = &self.lora else {
            return Ok(());
        };
        let merged = self.merged.lock().map_err(|_| WeightsError::Lora {
            path: lora.dir().to_path_buf(),
            message: "merge bookkeeping poisoned by an earlier panic".into(),
        })?;
        let unused: Vec<&str> = lora
            .target_weights()
            .filter(|w| !merged.contains(*w))
            .collect();
        if !unused.is_empty() {
            return Err(WeightsError::Lora {
                path: lora.dir().to_path_buf(),
                message: format!(
                    "{} adapted weights do not exist in the model, e.g. {}",
                    unused.len(),
                    unused[0]
                ),
            });
        }
        Ok(())
    }

    fn load(
        &self,
        name: &str,
        expected: Option<&Shape>,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let full = format!("{}{name}", self.prefix);
        let Some(info) = self.shards.info(&full) else {
            candle_core::bail!("missing tensor {full} in {}", self.shards.describe())
        };
        let file = self
            .shards
            .file_of(&full)
            .map(|p| p.display().to_string())
            .unwrap_or_default();
        if !is_float(info.dtype) {
            candle_core::bail!(
                "tensor {full} in {file} has dtype {:?}, expected a float type",
                info.dtype
            )
        }
        if let Some(expected) = expected {
            if info.shape != expected.dims() {
                candle_core::bail!(
                    "tensor {full} in {file} has shape {:?}, expected {:?}",
                    info.shape,
                    expected.dims()
                )
            }
        }
        let mut tensor = self.shards.load(&full, dev)?;
        self.progress
            .inc(info.shape.iter().product::<usize>() as u64 * info.dtype.bitsize() as u64 / 8);
        if let Some(delta) = self
            .lora
            .as_ref()
            .map(|l| l.delta(name, dev))
            .transpose()?
            .flatten()
        {
            // Merge in f32 whatever the storage dtype, as peft's merge_and_unload does in the weight dtype
            // only after upcasting the update.
            tensor = (tensor.to_dtype(DType::F32)? + delta.to_dtype(DType::F32)?)?;
            if let Ok(mut merged) = self.merged.lock() {
                merged.insert(name.to_string());
            }
        }
        tensor.to_dtype(dtype)
    }
}

impl SimpleBackend for CheckpointBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.load(name, Some(&s), dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.load(name, None, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.contains(name)
    }
}

/// `VarBuilder` wants an owned boxed backend; the checkpoint keeps one shared instance.
pub struct SharedBackend(pub Arc<CheckpointBackend>);

impl SimpleBackend for SharedBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.0.get(s, name, h, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.0.get_unchecked(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.contains(name)
    }
}
