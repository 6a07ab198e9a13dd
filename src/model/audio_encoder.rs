//! The audio tower of Qwen2.5-Omni's thinker (`thinker.audio_tower.*`), as transformers'
//! `Qwen2_5OmniAudioEncoder.forward`.
//!
//! Log-mel frames are cut into chunks of `2·n_window` frames (the last one shorter); each chunk goes
//! through the conv stem on its own, with zero padding at its edges and sinusoidal positions
//! restarting at 0. The transformer layers then attend only within a chunk (block-diagonal over
//! `cu_seqlens`), so all full chunks are processed as one batch and the tail chunk on its own. After
//! the layers, consecutive row pairs of each audio are averaged (`AvgPool1d(2, 2)`), then `ln_post`
//! and `proj` map them to the text width.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Activation, Conv1d, Conv1dConfig, LayerNorm, VarBuilder};

use super::linear::{linear, linear_no_bias, Linear};
use crate::config::AudioConfig;

/// Audio encoder LayerNorm epsilon (torch's `nn.LayerNorm` default).
const LAYER_NORM_EPS: f64 = 1e-5;

#[derive(Debug, thiserror::Error)]
pub enum AudioEncoderError {
    #[error("audio_config.{field}: {message}")]
    Config {
        field: &'static str,
        message: String,
    },
    #[error("loading the audio encoder weights: {0}")]
    Weights(#[source] candle_core::Error),
    #[error("audio encoder input: {0}")]
    Input(String),
    #[error("audio encoder forward: {0}")]
    Forward(#[from] candle_core::Error),
}

/// Output rows for `frames` log-mel frames, as transformers' `_get_feat_extract_output_lengths`.
pub fn output_len(frames: usize) -> usize {
    if frames == 0 {
        return 0;
    }
    let after_conv = (frames - 1) / 2 + 1;
    // (after_conv − 2) // 2 + 1 with Python's floor division.
    after_conv / 2
}

/// Rows that conv2 (stride 2, padding 1) leaves of a chunk of `frames` frames.
pub fn rows_after_conv(frames: usize) -> usize {
    frames.div_ceil(2)
}

pub struct AudioEncoder {
    conv1: Conv1d,
    conv2: Conv1d,
    /// Sinusoidal table rows `0..n_window` (`SinusoidsPositionEmbedding`).
    positions: Tensor,
    layers: Vec<EncoderLayer>,
    ln_post: LayerNorm,
    proj: Linear,
    n_mels: usize,
    n_window: usize,
    d_model: usize,
    output_dim: usize,
    /// The weights' dtype: inputs are cast to it, outputs come back as f32.
    dtype: DType,
}

impl AudioEncoder {
    /// Builds the encoder from `vb` at the `thinker.audio_tower` prefix.
    pub fn new(cfg: &AudioConfig, vb: VarBuilder) -> Result<Self, AudioEncoderError> {
        validate(cfg)?;
        let activation = parse_activation(&cfg.activation_function)?;
        let w = AudioEncoderError::Weights;
        let (d, n_mels) = (cfg.d_model, cfg.num_mel_bins);
        let conv = |stride| Conv1dConfig {
            padding: 1,
            stride,
            ..Default::default()
        };
        let conv1 = candle_nn::conv1d(n_mels, d, 3, conv(1), vb.pp("conv1")).map_err(w)?;
        let conv2 = candle_nn::conv1d(d, d, 3, conv(2), vb.pp("conv2")).map_err(w)?;
        let layers = (0..cfg.encoder_layers)
            .map(|i| EncoderLayer::new(cfg, activation, vb.pp("layers").pp(i)))
            .collect::<candle_core::Result<Vec<_>>>()
            .map_err(w)?;
        let ln_post = candle_nn::layer_norm(d, LAYER_NORM_EPS, vb.pp("ln_post")).map_err(w)?;
        let proj = linear(d, cfg.output_dim, vb.pp("proj")).map_err(w)?;
        let positions = sinusoids(cfg.n_window, d, vb.device())
            .and_then(|p| p.to_dtype(vb.dtype()))
            .map_err(w)?;
        Ok(Self {
            conv1,
            conv2,
            positions,
            layers,
            ln_post,
            proj,
            n_mels,
            n_window: cfg.n_window,
            d_model: d,
            output_dim: cfg.output_dim,
            dtype: vb.dtype(),
        })
    }

    /// Frames per attention chunk: `2·n_window`.
    pub fn chunk_frames(&self) -> usize {
        2 * self.n_window
    }

    pub fn output_dim(&self) -> usize {
        self.output_dim
    }

    pub fn device(&self) -> &Device {
        self.positions.device()
    }

    /// Encodes one audio: `[n_mels, F]` log-mel frames to `[output_len(F), output_dim]`.
    pub fn forward(&self, features: &Tensor) -> Result<Tensor, AudioEncoderError> {
        let mut out = self.forward_batch(std::slice::from_ref(features))?;
        Ok(out.remove(0))
    }

    /// Encodes several audios at once (their full chunks share one batch), as `get_audio_features`
    /// does for a packed `input_features`; returns one `[output_len(F_i), output_dim]` per audio.
    pub fn forward_batch(&self, features: &[Tensor]) -> Result<Vec<Tensor>, AudioEncoderError> {
        let cl = self.chunk_frames();
        let mut frames = Vec::with_capacity(features.len());
        for (i, f) in features.iter().enumerate() {
            frames.push(self.check_features(f, i)?);
        }
        let features: Vec<Tensor> = features
            .iter()
            .map(|f| f.to_device(self.device())?.to_dtype(self.dtype))
            .collect::<candle_core::Result<_>>()?;
        // Full chunks of every audio as one [B, n_mels, cl] batch; the tails one by one.
        let mut full = Vec::new();
        let mut tails = Vec::new();
        for (f, &n) in features.iter().zip(&frames) {
            let n_full = n / cl;
            if n_full > 0 {
                let x = f
                    .narrow(1, 0, n_full * cl)?
                    .reshape((self.n_mels, n_full, cl))?;
                full.push(x.transpose(0, 1)?);
            }
            if n % cl != 0 {
                tails.push(f.narrow(1, n_full * cl, n % cl)?.unsqueeze(0)?);
            }
        }
        let full = match full.len() {
            0 => None,
            _ => Some(Tensor::cat(&full, 0)?.contiguous()?),
        };
        let hidden = self.hidden_states(full.as_ref(), &tails)?;
        // Rows are [all full chunks, audio by audio | tail of each audio with one]: regroup per audio.
        let full_rows: usize = frames.iter().map(|n| (n / cl) * self.n_window).sum();
        let (mut full_at, mut tail_at) = (0, full_rows);
        let mut out = Vec::with_capacity(features.len());
        for &n in &frames {
            let head = (n / cl) * self.n_window;
            let tail = rows_after_conv(n % cl);
            let mut parts = Vec::with_capacity(2);
            if head > 0 {
                parts.push(hidden.narrow(0, full_at, head)?);
            }
            if tail > 0 {
                parts.push(hidden.narrow(0, tail_at, tail)?);
            }
            full_at += head;
            tail_at += tail;
            out.push(self.project(&Tensor::cat(&parts, 0)?)?);
        }
        Ok(out)
    }

    /// Conv stem and layers for one chunk of `[n_mels, c]` frames (`c ≤ 2·n_window`), without
    /// pooling: `[rows_after_conv(c), d_model]`. For chunk-wise (streaming) encoding.
    pub fn encode_chunk(&self, chunk: &Tensor) -> Result<Tensor, AudioEncoderError> {
        let c = self.check_features(chunk, 0)?;
        if c > self.chunk_frames() {
            return Err(AudioEncoderError::Input(format!(
                "a chunk holds at most {} frames, got {c}",
                self.chunk_frames()
            )));
        }
        let x = chunk
            .to_device(self.device())?
            .to_dtype(self.dtype)?
            .unsqueeze(0)?;
        Ok(if c == self.chunk_frames() {
            self.hidden_states(Some(&x), &[])?
        } else {
            self.hidden_states(None, &[x])?
        })
    }

    /// Average pooling of consecutive row pairs (an odd last row is dropped), `ln_post`, `proj`:
    /// `[rows, d_model]` of one audio to `[rows / 2, output_dim]`.
    pub fn project(&self, hidden: &Tensor) -> Result<Tensor, AudioEncoderError> {
        let pairs = hidden.dim(0)? / 2;
        if pairs == 0 {
            return Ok(Tensor::zeros(
                (0, self.output_dim),
                DType::F32,
                self.device(),
            )?);
        }
        let x = hidden
            .narrow(0, 0, 2 * pairs)?
            .reshape((pairs, 2, self.d_model))?;
        // (a + b) / 2, as the reference's index-based pooling.
        let pooled = ((x.narrow(1, 0, 1)? + x.narrow(1, 1, 1)?)? / 2.0)?.squeeze(1)?;
        Ok(self
            .proj
            .forward(&self.ln_post.forward(&pooled)?)?
            .to_dtype(DType::F32)?)
    }

    fn check_features(&self, f: &Tensor, index: usize) -> Result<usize, AudioEncoderError> {
        match f.dims() {
            [m, n] if *m == self.n_mels && *n > 0 => Ok(*n),
            dims => Err(AudioEncoderError::Input(format!(
                "audio {index}: features must be [{}, frames ≥ 1], got {dims:?}",
                self.n_mels
            ))),
        }
    }

    /// Stem + layers over `full` ([B, n_mels, 2·n_window]) and `tails` ([1, n_mels, c] each);
    /// returns the rows of the full chunks, then those of each tail.
    fn hidden_states(
        &self,
        full: Option<&Tensor>,
        tails: &[Tensor],
    ) -> candle_core::Result<Tensor> {
        let mut groups = Vec::with_capacity(tails.len() + 1);
        if let Some(x) = full {
            groups.push(self.stem(x)?);
        }
        for x in tails {
            groups.push(self.stem(x)?);
        }
        // Each group is [chunks, rows, d]: attention stays within a chunk.
        let mut shapes = Vec::with_capacity(groups.len());
        let mut flat = Vec::with_capacity(groups.len());
        for g in &groups {
            let (chunks, rows, d) = g.dims3()?;
            shapes.push((chunks, rows));
            flat.push(g.reshape((chunks * rows, d))?);
        }
        let mut x = Tensor::cat(&flat, 0)?;
        for layer in &self.layers {
            x = layer.forward(&x, &shapes)?;
        }
        Ok(x)
    }

    /// conv1 → GELU → conv2 → GELU → + positions: [B, n_mels, c] to [B, rows_after_conv(c), d].
    fn stem(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = self.conv1.forward(x)?.gelu_erf()?;
        let x = self.conv2.forward(&x)?.gelu_erf()?.transpose(1, 2)?;
        let rows = x.dim(1)?;
        x.broadcast_add(&self.positions.narrow(0, 0, rows)?)?
            .contiguous()
    }
}

fn validate(cfg: &AudioConfig) -> Result<(), AudioEncoderError> {
    let bad = |field, message: String| Err(AudioEncoderError::Config { field, message });
    if cfg.d_model < 4 || !cfg.d_model.is_multiple_of(2) {
        return bad(
            "d_model",
            format!(
                "{} must be even and at least 4 (sinusoidal positions)",
                cfg.d_model
            ),
        );
    }
    if cfg.encoder_attention_heads == 0 || !cfg.d_model.is_multiple_of(cfg.encoder_attention_heads)
    {
        return bad(
            "encoder_attention_heads",
            format!(
                "{} does not divide d_model {}",
                cfg.encoder_attention_heads, cfg.d_model
            ),
        );
    }
    if cfg.n_window == 0 {
        return bad("n_window", "must be at least 1".into());
    }
    if cfg.n_window > cfg.max_source_positions {
        return bad(
            "n_window",
            format!(
                "{} exceeds max_source_positions {}",
                cfg.n_window, cfg.max_source_positions
            ),
        );
    }
    if cfg.num_mel_bins == 0 {
        return bad("num_mel_bins", "must be at least 1".into());
    }
    Ok(())
}

/// The same parser as the text and vision towers' (and the config check's), so that the tower never
/// runs a name the config check refused (candle's serde names took `swiglu`, `hardswish`, …).
fn parse_activation(name: &str) -> Result<Activation, AudioEncoderError> {
    crate::config::parse_activation(name).map_err(|message| AudioEncoderError::Config {
        field: "activation_function",
        message,
    })
}

/// `SinusoidsPositionEmbedding` rows `0..rows`, mirroring its f32 steps: inv_timescales =
/// exp(f32(−ln(10000)/(d/2−1)) · k), scaled_time = t · inv (f32), then [sin | cos].
fn sinusoids(rows: usize, channels: usize, device: &Device) -> candle_core::Result<Tensor> {
    let half = channels / 2;
    let increment = (10000f64.ln() / (half - 1) as f64) as f32;
    let inv: Vec<f32> = (0..half)
        .map(|k| ((-increment * k as f32) as f64).exp() as f32)
        .collect();
    let mut table = vec![0f32; rows * channels];
    for t in 0..rows {
        for (k, inv_k) in inv.iter().enumerate() {
            let arg = (t as f32 * inv_k) as f64;
            table[t * channels + k] = arg.sin() as f32;
            table[t * channels + half + k] = arg.cos() as f32;
        }
    }
    Tensor::from_vec(table, (rows, channels), device)
}

struct EncoderLayer {
    self_attn: ChunkedAttention,
    self_attn_layer_norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    final_layer_norm: LayerNorm,
    activation: Activation,
}

impl EncoderLayer {
    fn new(cfg: &AudioConfig, activation: Activation, vb: VarBuilder) -> candle_core::Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            self_attn: ChunkedAttention::new(cfg, vb.pp("self_attn"))?,
            self_attn_layer_norm: candle_nn::layer_norm(
                d,
                LAYER_NORM_EPS,
                vb.pp("self_attn_layer_norm"),
            )?,
            fc1: linear(d, cfg.encoder_ffn_dim, vb.pp("fc1"))?,
            fc2: linear(cfg.encoder_ffn_dim, d, vb.pp("fc2"))?,
            final_layer_norm: candle_nn::layer_norm(d, LAYER_NORM_EPS, vb.pp("final_layer_norm"))?,
            activation,
        })
    }

    /// Pre-LN block over `x` = [rows, d]; `groups` lists (chunks, rows per chunk) in row order.
    fn forward(&self, x: &Tensor, groups: &[(usize, usize)]) -> candle_core::Result<Tensor> {
        let h = self
            .self_attn
            .forward(&self.self_attn_layer_norm.forward(x)?, groups)?;
        let x = (x + h)?;
        let h = self.final_layer_norm.forward(&x)?;
        let h = self
            .fc2
            .forward(&self.activation.forward(&self.fc1.forward(&h)?)?)?;
        x + h
    }
}

/// Bidirectional self-attention restricted to each chunk (`Qwen2_5OmniAudioAttention`); k has no bias.
struct ChunkedAttention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    heads: usize,
    head_dim: usize,
}

impl ChunkedAttention {
    fn new(cfg: &AudioConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            q_proj: linear(d, d, vb.pp("q_proj"))?,
            k_proj: linear_no_bias(d, d, vb.pp("k_proj"))?,
            v_proj: linear(d, d, vb.pp("v_proj"))?,
            out_proj: linear(d, d, vb.pp("out_proj"))?,
            heads: cfg.encoder_attention_heads,
            head_dim: cfg.head_dim(),
        })
    }

    fn forward(&self, x: &Tensor, groups: &[(usize, usize)]) -> candle_core::Result<Tensor> {
        let q = self.q_proj.forward(x)?;
        let k = self.k_proj.forward(x)?;
        let v = self.v_proj.forward(x)?;
        let scale = (self.head_dim as f64).powf(-0.5);
        let mut outputs = Vec::with_capacity(groups.len());
        let mut at = 0;
        for &(chunks, rows) in groups {
            let n = chunks * rows;
            // [n, d] → [chunks, heads, rows, head_dim]
            let split = |t: &Tensor| {
                t.narrow(0, at, n)?
                    .reshape((chunks, rows, self.heads, self.head_dim))?
                    .transpose(1, 2)?
                    .contiguous()
            };
            let (q, k, v) = (split(&q)?, split(&k)?, split(&v)?);
            let scores = (q.matmul(&k.t()?)? * scale)?;
            let probs = candle_nn::ops::softmax_last_dim(&scores)?;
            let o = probs
                .matmul(&v)?
                .transpose(1, 2)?
                .reshape((n, self.heads * self.head_dim))?;
            outputs.push(o);
            at += n;
        }
        self.out_proj.forward(&Tensor::cat(&outputs, 0)?)
    }
}

#[cfg(test)]
mod tests;
