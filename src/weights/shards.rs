//! The safetensors files of a checkpoint: a single `model.safetensors`, or shards listed by
//! `model.safetensors.index.json`. Files are memory-mapped; a tensor is read only when asked for, so
//! the talker and token2wav tensors of a full Omni checkpoint never reach memory.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{Device, Tensor};

use super::WeightsError;

pub struct Shards {
    files: Vec<PathBuf>,
    mmaps: Vec<MmapedSafetensors>,
    /// tensor name → index into `files`.
    routing: HashMap<String, usize>,
}

/// Metadata of one stored tensor.
#[derive(Debug, Clone)]
pub struct TensorInfo {
    pub dtype: safetensors::Dtype,
    pub shape: Vec<usize>,
}

impl Shards {
    pub fn open(dir: &Path) -> Result<Self, WeightsError> {
        let index = dir.join("model.safetensors.index.json");
        let single = dir.join("model.safetensors");
        let (files, weight_map) = if index.is_file() {
            let weight_map = read_index(&index)?;
            let dir = index.parent().unwrap_or(Path::new("."));
            let mut names: Vec<&String> = weight_map.values().collect();
            names.sort_unstable();
            names.dedup();
            let files = names.into_iter().map(|n| dir.join(n)).collect();
            (files, Some(weight_map))
        } else if single.is_file() {
            (vec![single], None)
        } else {
            return Err(WeightsError::MissingFile {
                path: single,
                what: "weights (model.safetensors or model.safetensors.index.json)",
            });
        };
        let mut mmaps = Vec::with_capacity(files.len());
        let mut routing = HashMap::new();
        for (i, file) in files.iter().enumerate() {
            if !file.is_file() {
                return Err(WeightsError::MissingFile {
                    path: file.clone(),
                    what: "weight shard named by the index",
                });
            }
            // SAFETY: the file is mapped read-only; like every mmap-based loader we rely on it not
            // being truncated while the model is loaded.
            let mmap =
                unsafe { MmapedSafetensors::new(file) }.map_err(|e| WeightsError::BadFile {
                    path: file.clone(),
                    message: format!("not a valid safetensors file: {e}"),
                })?;
            for (name, _) in mmap.tensors() {
                routing.insert(name, i);
            }
            mmaps.push(mmap);
        }
        if let Some(weight_map) = &weight_map {
            check_index_consistency(&index, weight_map, &files, &routing)?;
        }
        Ok(Self {
            files,
            mmaps,
            routing,
        })
    }

    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    pub fn contains(&self, name: &str) -> bool {
        self.routing.contains_key(name)
    }

    /// All tensor names with their metadata (headers only; nothing is read).
    pub fn infos(&self) -> Vec<(String, TensorInfo)> {
        let mut out = Vec::with_capacity(self.routing.len());
        for mmap in &self.mmaps {
            for (name, view) in mmap.tensors() {
                out.push((
                    name,
                    TensorInfo {
                        dtype: view.dtype(),
                        shape: view.shape().to_vec(),
                    },
                ));
            }
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    pub fn info(&self, name: &str) -> Option<TensorInfo> {
        let i = *self.routing.get(name)?;
        let view = self.mmaps[i].get(name).ok()?;
        Some(TensorInfo {
            dtype: view.dtype(),
            shape: view.shape().to_vec(),
        })
    }

    /// The file holding `name`.
    pub fn file_of(&self, name: &str) -> Option<&Path> {
        self.routing.get(name).map(|&i| self.files[i].as_path())
    }

    /// Reads one tensor in its stored dtype.
    pub fn load(&self, name: &str, device: &Device) -> candle_core::Result<Tensor> {
        let Some(&i) = self.routing.get(name) else {
            candle_core::bail!("tensor {name} not found in {}", self.describe())
        };
        self.mmaps[i].load(name, device).map_err(|e| {
            candle_core::Error::Msg(format!(
                "{}: cannot read tensor {name}: {e}",
                self.files[i].display()
            ))
        })
    }

    /// "dir/model.safetensors" or "dir (3 shards)" for messages.
    pub fn describe(&self) -> String {
        match self.files.as_slice() {
            [one] => one.display().to_string(),
            many => format!(
                "{} ({} shards)",
                many[0].parent().unwrap_or(Path::new(".")).display(),
                many.len()
            ),
        }
    }
}

/// Whether a stored dtype can become a float weight.
pub fn is_float(dtype: safetensors::Dtype) -> bool {
    matches!(
        dtype,
        safetensors::Dtype::F32
            | safetensors::Dtype::F16
            | safetensors::Dtype::BF16
            | safetensors::Dtype::F64
    )
}

/// `weight_map` of `model.safetensors.index.json`: tensor name → shard file name.
fn read_index(index: &Path) -> Result<HashMap<String, String>, WeightsError> {
    let bad = |message: String| WeightsError::BadFile {
        path: index.to_path_buf(),
        message,
    };
    let text = std::fs::read_to_string(index).map_err(|source| WeightsError::Io {
        path: index.to_path_buf(),
        source,
    })?;
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| bad(format!("invalid JSON: {e}")))?;
    let map = json
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| bad("no weight_map object".into()))?;
    map.iter()
        .map(|(name, file)| match file.as_str() {
            Some(file) => Ok((name.clone(), file.to_string())),
            None => Err(bad(format!("weight_map entry {name} is not a file name"))),
        })
        .collect()
}

/// Every tensor the index names must be in the shard it names.
fn check_index_consistency(
    index: &Path,
    weight_map: &HashMap<String, String>,
    files: &[PathBuf],
    routing: &HashMap<String, usize>,
) -> Result<(), WeightsError> {
    for (name, file) in weight_map {
        let found = routing.get(name).map(|&i| &files[i]);
        if found.and_then(|p| p.file_name()).and_then(|f| f.to_str()) != Some(file.as_str()) {
            return Err(WeightsError::BadFile {
                path: index.to_path_buf(),
                message: format!(
                    "tensor {name} is listed in {file} but that shard does not hold it"
                ),
            });
        }
    }
    Ok(())
}
