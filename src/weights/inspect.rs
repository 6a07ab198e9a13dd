//! `echovla inspect`: the towers' dimensions, parameter counts and weight memory, computed from the
//! config alone (so it works on a bare `config.json`) and, where weights exist, counted from the files.

use serde::Serialize;

use super::Shards;
use crate::config::{AudioConfig, ModelConfig, TextConfig, VisionConfig};

/// Parameters per tower.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
pub struct TowerParams {
    pub text: u64,
    pub vision: u64,
    pub audio: u64,
}

impl TowerParams {
    pub fn total(&self) -> u64 {
        self.text + self.vision + self.audio
    }
}

/// Parameter counts implied by the config, as the released checkpoint layout stores them.
/// `tied`: whether the LM head shares the embedding matrix (no `lm_head.weight` tensor).
pub fn params_from_config(cfg: &ModelConfig, tied: bool) -> TowerParams {
    let t = &cfg.thinker;
    TowerParams {
        text: text_params(&t.text_config, tied),
        vision: vision_params(&t.vision_config),
        audio: audio_params(&t.audio_config),
    }
}

fn linear(i: usize, o: usize, bias: bool) -> u64 {
    (i * o + if bias { o } else { 0 }) as u64
}

fn text_params(c: &TextConfig, tied: bool) -> u64 {
    let (h, kv) = (c.hidden_size, c.num_key_value_heads * c.head_dim());
    let attn = linear(h, h, true) + 2 * linear(h, kv, true) + linear(h, h, false);
    let mlp = 3 * linear(h, c.intermediate_size, false);
    let layer = attn + mlp + 2 * h as u64;
    let embed = (c.vocab_size * h) as u64;
    let head = if tied { 0 } else { embed };
    embed + c.num_hidden_layers as u64 * layer + h as u64 + head
}

fn vision_params(c: &VisionConfig) -> u64 {
    let d = c.hidden_size;
    let patch = (d * c.in_channels * c.temporal_patch_size * c.patch_size * c.patch_size) as u64;
    let attn = 4 * linear(d, d, true);
    let mlp = 2 * linear(d, c.intermediate_size, true) + linear(c.intermediate_size, d, true);
    let block = attn + mlp + 2 * d as u64;
    let merged = d * c.spatial_merge_size * c.spatial_merge_size;
    let merger = d as u64 + linear(merged, merged, true) + linear(merged, c.out_hidden_size, true);
    patch + c.depth as u64 * block + merger
}

fn audio_params(c: &AudioConfig) -> u64 {
    let d = c.d_model;
    let conv1 = (d * c.num_mel_bins * 3 + d) as u64;
    let conv2 = (d * d * 3 + d) as u64;
    let attn = 3 * linear(d, d, true) + linear(d, d, false); // k_proj has no bias
    let ffn = linear(d, c.encoder_ffn_dim, true) + linear(c.encoder_ffn_dim, d, true);
    let layer = attn + ffn + 4 * d as u64;
    let tail = 2 * d as u64 + linear(d, c.output_dim, true) + 2 * c.output_dim as u64;
    conv1 + conv2 + c.encoder_layers as u64 * layer + tail
}

/// Parameters per tower counted from the checkpoint's tensor headers (thinker only).
pub fn params_from_weights(shards: &Shards, prefix: &str) -> TowerParams {
    let mut p = TowerParams::default();
    for (name, info) in shards.infos() {
        let Some(rest) = name.strip_prefix(prefix) else {
            continue;
        };
        let n: u64 = info.shape.iter().product::<usize>() as u64;
        if rest.starts_with("visual.") {
            p.vision += n;
        } else if rest.starts_with("audio_tower.") {
            p.audio += n;
        } else if rest.starts_with("model.") || rest.starts_with("lm_head.") {
            p.text += n;
        }
    }
    p
}

/// What `inspect` reports.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub kind: crate::config::CheckpointKind,
    pub text: TextDims,
    pub vision: VisionDims,
    pub audio: AudioDims,
    pub tied_embeddings: bool,
    pub params: TowerParams,
    pub total_params: u64,
    /// Weight bytes of the thinker in f32, bf16 and f16.
    pub memory_bytes: MemoryBytes,
    /// Counted from the files, when weights are present.
    pub params_in_files: Option<TowerParams>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TextDims {
    pub hidden_size: usize,
    pub layers: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub intermediate_size: usize,
    pub vocab_size: usize,
    pub mrope_section: Vec<usize>,
    pub rope_theta: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct VisionDims {
    pub hidden_size: usize,
    pub depth: usize,
    pub heads: usize,
    pub intermediate_size: usize,
    pub patch_size: usize,
    pub spatial_merge_size: usize,
    pub temporal_patch_size: usize,
    pub window_size: usize,
    pub fullatt_block_indexes: Vec<usize>,
    pub out_hidden_size: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct AudioDims {
    pub d_model: usize,
    pub layers: usize,
    pub heads: usize,
    pub ffn_dim: usize,
    pub num_mel_bins: usize,
    pub n_window: usize,
    pub output_dim: usize,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct MemoryBytes {
    pub f32: u64,
    pub bf16: u64,
    pub f16: u64,
}

impl Report {
    /// `shards`: the checkpoint's weights when present. Tying is read off the files when they exist
    /// (an `lm_head.weight` means untied), else from the config.
    pub fn new(cfg: &ModelConfig, shards: Option<&Shards>) -> Self {
        let prefix = cfg.kind.weight_prefix();
        let tied = match shards {
            Some(s) => !s.contains(&format!("{prefix}lm_head.weight")),
            None => cfg.thinker.tie_word_embeddings,
        };
        let params = params_from_config(cfg, tied);
        let total = params.total();
        let t = &cfg.thinker.text_config;
        let v = &cfg.thinker.vision_config;
        let a = &cfg.thinker.audio_config;
        Self {
            kind: cfg.kind,
            text: TextDims {
                hidden_size: t.hidden_size,
                layers: t.num_hidden_layers,
                heads: t.num_attention_heads,
                kv_heads: t.num_key_value_heads,
                head_dim: t.head_dim(),
                intermediate_size: t.intermediate_size,
                vocab_size: t.vocab_size,
                mrope_section: t.rope.mrope_section.clone(),
                rope_theta: t.rope.rope_theta,
            },
            vision: VisionDims {
                hidden_size: v.hidden_size,
                depth: v.depth,
                heads: v.num_heads,
                intermediate_size: v.intermediate_size,
                patch_size: v.patch_size,
                spatial_merge_size: v.spatial_merge_size,
                temporal_patch_size: v.temporal_patch_size,
                window_size: v.window_size,
                fullatt_block_indexes: v.fullatt_block_indexes.clone(),
                out_hidden_size: v.out_hidden_size,
            },
            audio: AudioDims {
                d_model: a.d_model,
                layers: a.encoder_layers,
                heads: a.encoder_attention_heads,
                ffn_dim: a.encoder_ffn_dim,
                num_mel_bins: a.num_mel_bins,
                n_window: a.n_window,
                output_dim: a.output_dim,
            },
            tied_embeddings: tied,
            params,
            total_params: total,
            memory_bytes: MemoryBytes {
                f32: total * 4,
                bf16: total * 2,
                f16: total * 2,
            },
            params_in_files: shards.map(|s| params_from_weights(s, prefix)),
        }
    }

    /// Human-readable form.
    pub fn render(&self) -> String {
        let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
        let m = |n: u64| n as f64 / 1e6;
        let t = &self.text;
        let v = &self.vision;
        let a = &self.audio;
        let mut s = String::new();
        s.push_str(&format!("checkpoint: {:?}\n", self.kind));
        s.push_str(&format!(
            "text:   hidden {} · {} layers · {} heads / {} kv (head_dim {}) · ffn {} · vocab {} · mrope {:?} · theta {} · {} embeddings\n",
            t.hidden_size, t.layers, t.heads, t.kv_heads, t.head_dim, t.intermediate_size, t.vocab_size,
            t.mrope_section, t.rope_theta, if self.tied_embeddings { "tied" } else { "untied" }
        ));
        s.push_str(&format!(
            "vision: hidden {} · {} blocks · {} heads · ffn {} · patch {} · merge {} · temporal {} · window {} · full attention at {:?} · out {}\n",
            v.hidden_size, v.depth, v.heads, v.intermediate_size, v.patch_size, v.spatial_merge_size,
            v.temporal_patch_size, v.window_size, v.fullatt_block_indexes, v.out_hidden_size
        ));
        s.push_str(&format!(
            "audio:  d_model {} · {} layers · {} heads · ffn {} · {} mel bins · n_window {} · out {}\n",
            a.d_model, a.layers, a.heads, a.ffn_dim, a.num_mel_bins, a.n_window, a.output_dim
        ));
        s.push_str(&format!(
            "parameters: text {:.2} M · vision {:.2} M · audio {:.2} M · total {:.2} M ({})\n",
            m(self.params.text),
            m(self.params.vision),
            m(self.params.audio),
            m(self.total_params),
            self.total_params
        ));
        if let Some(f) = &self.params_in_files {
            s.push_str(&format!(
                "in files:   text {} · vision {} · audio {}{}\n",
                f.text,
                f.vision,
                f.audio,
                if *f == self.params {
                    " (matches the config)"
                } else {
                    " (DIFFERS from the config)"
                }
            ));
        }
        s.push_str(&format!(
            "weights memory: f32 {:.2} GiB · bf16 {:.2} GiB · f16 {:.2} GiB\n",
            gib(self.memory_bytes.f32),
            gib(self.memory_bytes.bf16),
            gib(self.memory_bytes.f16)
        ));
        s
    }
}
