//! The safetensors files of a checkpoint: a single `model.safetensors`, or shards listed by
//! `model.safetensors.index.json`. Headers are read once at open; a tensor's bytes are read only when
//! it is asked for (so the talker and token2wav tensors of a full Omni checkpoint never reach
//! memory), straight from the file into the tensor's own buffer: no mapping of the file stays
//! resident beside the copy, so loading peaks at the weights' size plus one dtype conversion.

use std::collections::HashMap;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use safetensors::tensor::Metadata;

use super::WeightsError;

pub struct Shards {
    files: Vec<PathBuf>,
    shards: Vec<ShardFile>,
    /// tensor name → index into `files`.
    routing: HashMap<String, usize>,
}

/// One open safetensors file: its validated header and where its data starts.
struct ShardFile {
    file: File,
    metadata: Metadata,
    data_start: u64,
}

impl ShardFile {
    fn open(path: &Path) -> Result<Self, WeightsError> {
        let bad = |message: String| WeightsError::BadFile {
            path: path.to_path_buf(),
            message,
        };
        let file = File::open(path).map_err(|source| WeightsError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        // The header is validated by safetensors itself (offsets contiguous, sizes matching shapes,
        // the data filling the file); only the header's pages of the mapping are touched, and the
        // mapping is dropped before any tensor is read.
        // SAFETY: mapped read-only and only for the duration of this parse.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|source| WeightsError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let (header_len, metadata) = safetensors::SafeTensors::read_metadata(&map)
            .map_err(|e| bad(format!("not a valid safetensors file: {e}")))?;
        drop(map);
        Ok(Self {
            file,
            metadata,
            data_start: 8 + header_len as u64,
        })
    }

    /// Reads one tensor into a buffer of its stored dtype (one read, no intermediate copy).
    fn load(&self, name: &str, device: &Device) -> Result<Tensor, String> {
        use safetensors::Dtype as St;
        let info = self
            .metadata
            .info(name)
            .ok_or_else(|| format!("no tensor {name}"))?;
        let offset = self.data_start + info.data_offsets.0 as u64;
        let shape = info.shape.clone();
        let n: usize = shape.iter().product();
        let tensor = match info.dtype {
            St::F32 => Tensor::from_vec(self.read_words::<f32>(offset, n)?, shape, &Device::Cpu),
            St::F64 => Tensor::from_vec(self.read_words::<f64>(offset, n)?, shape, &Device::Cpu),
            St::F16 => {
                let bits = self.read_words::<u16>(offset, n)?;
                let v: Vec<half::f16> = bits.into_iter().map(half::f16::from_bits).collect();
                Tensor::from_vec(v, shape, &Device::Cpu)
            }
            St::BF16 => {
                let bits = self.read_words::<u16>(offset, n)?;
                let v: Vec<half::bf16> = bits.into_iter().map(half::bf16::from_bits).collect();
                Tensor::from_vec(v, shape, &Device::Cpu)
            }
            St::I64 => Tensor::from_vec(self.read_words::<i64>(offset, n)?, shape, &Device::Cpu),
            St::U32 => Tensor::from_vec(self.read_words::<u32>(offset, n)?, shape, &Device::Cpu),
            St::U8 => Tensor::from_vec(self.read_words::<u8>(offset, n)?, shape, &Device::Cpu),
            other => return Err(format!("tensor {name} has unsupported dtype {other:?}")),
        }
        .map_err(|e| e.to_string())?;
        if device.is_cpu() {
            Ok(tensor)
        } else {
            tensor.to_device(device).map_err(|e| e.to_string())
        }
    }

    /// `n` little-endian words at `offset` (safetensors is little-endian, as every host candle
    /// runs on).
    fn read_words<T: bytemuck::Pod + Default>(
        &self,
        offset: u64,
        n: usize,
    ) -> Result<Vec<T>, String> {
        let mut words = vec![T::default(); n];
        self.file
            .read_exact_at(bytemuck::cast_slice_mut(&mut words), offset)
            .map_err(|e| {
                format!(
                    "reading {} bytes at {offset}: {e}",
                    n * std::mem::size_of::<T>()
                )
            })?;
        Ok(words)
    }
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
        let mut shards = Vec::with_capacity(files.len());
        let mut routing = HashMap::new();
        for (i, file) in files.iter().enumerate() {
            if !file.is_file() {
                return Err(WeightsError::MissingFile {
                    path: file.clone(),
                    what: "weight shard named by the index",
                });
            }
            let shard = ShardFile::open(file)?;
            for name in shard.metadata.tensors().into_keys() {
                routing.insert(name, i);
            }
            shards.push(shard);
        }
        if let Some(weight_map) = &weight_map {
            check_index_consistency(&index, weight_map, &files, &routing)?;
        }
        Ok(Self {
            files,
            shards,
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
        for shard in &self.shards {
            for (name, info) in shard.metadata.tensors() {
                out.push((
                    name,
                    TensorInfo {
                        dtype: info.dtype,
                        shape: info.shape.clone(),
                    },
                ));
            }
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    pub fn info(&self, name: &str) -> Option<TensorInfo> {
        let i = *self.routing.get(name)?;
        let info = self.shards[i].metadata.info(name)?;
        Some(TensorInfo {
            dtype: info.dtype,
            shape: info.shape.clone(),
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
        self.shards[i].load(name, device).map_err(|e| {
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
