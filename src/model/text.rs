//! The thinker's text decoder (`Qwen2_5OmniThinkerTextModel`): Qwen2 blocks — GQA with q/k/v bias,
//! RMSNorm, SwiGLU — with the 3-D multimodal rotary embedding (M-RoPE, `mrope_section`).
//!
//! Weights under `model.*` and `lm_head.weight` of the thinker (the embedding matrix when absent).

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Embedding, VarBuilder};

use super::attention::causal_attention;
use super::decode_attention::decode_attention_rows;
use super::kv_cache::KvCache;
use super::linear::{linear, linear_no_bias, Linear};
use super::quant::Quant;
use crate::config::TextConfig;

/// 3-D position ids (t, h, w) of a run of tokens, as `get_rope_index` produces them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Positions3 {
    pub t: Vec<i64>,
    pub h: Vec<i64>,
    pub w: Vec<i64>,
}

impl Positions3 {
    /// Text positions `start..start+len` on all three axes.
    pub fn text(start: i64, len: usize) -> Self {
        let p: Vec<i64> = (start..start + len as i64).collect();
        Self {
            t: p.clone(),
            h: p.clone(),
            w: p,
        }
    }

    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// Appends `other`'s rows.
    pub fn extend(&mut self, other: &Positions3) {
        self.t.extend_from_slice(&other.t);
        self.h.extend_from_slice(&other.h);
        self.w.extend_from_slice(&other.w);
    }

    /// Rows `a..b`.
    pub fn slice(&self, a: usize, b: usize) -> Positions3 {
        Positions3 {
            t: self.t[a..b].to_vec(),
            h: self.h[a..b].to_vec(),
            w: self.w[a..b].to_vec(),
        }
    }

    fn axis(&self, a: usize) -> &[i64] {
        match a {
            0 => &self.t,
            1 => &self.h,
            _ => &self.w,
        }
    }
}

/// RMSNorm computed in f32 whatever the weight dtype, as transformers' `Qwen2_5OmniRMSNorm`.
#[derive(Debug, Clone)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    pub fn new(size: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get(size, "weight")?,
            eps,
        })
    }
}

impl Module for RmsNorm {
    /// Output in the weight's dtype; the input may be f32 (the residual stream) or the weight dtype.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dtype = self.weight.dtype();
        if dtype == DType::F32 {
            return candle_nn::ops::rms_norm(
                &x.to_dtype(DType::F32)?,
                &self.weight,
                self.eps as f32,
            );
        }
        let ones = Tensor::ones(self.weight.dims1()?, DType::F32, x.device())?;
        let normed = candle_nn::ops::rms_norm(&x.to_dtype(DType::F32)?, &ones, self.eps as f32)?;
        normed.to_dtype(dtype)?.broadcast_mul(&self.weight)
    }
}

/// cos/sin tables of M-RoPE: frequency i takes its angle from axis (section of i) mod 3.
#[derive(Debug, Clone)]
pub struct MultimodalRotary {
    inv_freq: Vec<f32>,
    /// axis (0 = t, 1 = h, 2 = w) of each of the head_dim/2 frequencies.
    axis_of_freq: Vec<usize>,
}

impl MultimodalRotary {
    pub fn new(cfg: &TextConfig) -> Self {
        let dim = cfg.head_dim();
        let theta = cfg.rope.rope_theta as f32;
        // as transformers' compute_default_rope_parameters, in f32
        let inv_freq = (0..dim / 2)
            .map(|i| 1.0 / theta.powf((2 * i) as f32 / dim as f32))
            .collect();
        let axis_of_freq = cfg
            .rope
            .mrope_section
            .iter()
            .enumerate()
            .flat_map(|(k, &n)| std::iter::repeat_n(k % 3, n))
            .collect();
        Self {
            inv_freq,
            axis_of_freq,
        }
    }

    /// cos and sin, each `[len, head_dim/2]` in `dtype` (the rotate-half halves are identical).
    pub fn cos_sin(
        &self,
        pos: &Positions3,
        dtype: DType,
        device: &Device,
    ) -> Result<(Tensor, Tensor)> {
        let half = self.inv_freq.len();
        let len = pos.len();
        let mut cos = Vec::with_capacity(len * half);
        let mut sin = Vec::with_capacity(len * half);
        for l in 0..len {
            for (i, &f) in self.inv_freq.iter().enumerate() {
                let angle = pos.axis(self.axis_of_freq[i])[l] as f32 * f;
                cos.push(angle.cos());
                sin.push(angle.sin());
            }
        }
        let cos = Tensor::from_vec(cos, (len, half), device)?.to_dtype(dtype)?;
        let sin = Tensor::from_vec(sin, (len, half), device)?.to_dtype(dtype)?;
        Ok((cos, sin))
    }
}

#[derive(Debug, Clone)]
struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    num_heads: usize,
    num_kv_heads: usize,
    head_dim: usize,
}

impl Attention {
    fn new(cfg: &TextConfig, vb: VarBuilder, quant: Option<Quant>) -> Result<Self> {
        let head_dim = cfg.head_dim();
        let (h, kv) = (cfg.num_attention_heads, cfg.num_key_value_heads);
        let q = |l| quantized(l, quant);
        Ok(Self {
            q_proj: q(linear(cfg.hidden_size, h * head_dim, vb.pp("q_proj"))?)?,
            k_proj: q(linear(cfg.hidden_size, kv * head_dim, vb.pp("k_proj"))?)?,
            v_proj: q(linear(cfg.hidden_size, kv * head_dim, vb.pp("v_proj"))?)?,
            o_proj: q(linear_no_bias(
                h * head_dim,
                cfg.hidden_size,
                vb.pp("o_proj"),
            )?)?,
            num_heads: h,
            num_kv_heads: kv,
            head_dim,
        })
    }

    /// Rotated q and k, and v, each `[b, heads, l, d]` in f32.
    fn qkv(&self, x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, l, _) = x.dims3()?;
        // Rotary, scores, softmax and the KV cache are f32 whatever the weight dtype: bf16-rounded
        // scores of magnitude ~10 move the softmax by percents.
        let split = |t: Tensor, heads: usize| -> Result<Tensor> {
            t.reshape((b, l, heads, self.head_dim))?
                .transpose(1, 2)?
                .contiguous()?
                .to_dtype(DType::F32)
        };
        let q = split(self.q_proj.forward(x)?, self.num_heads)?;
        let k = split(self.k_proj.forward(x)?, self.num_kv_heads)?;
        let v = split(self.v_proj.forward(x)?, self.num_kv_heads)?;
        let q = candle_nn::rotary_emb::rope(&q, cos, sin)?;
        let k = candle_nn::rotary_emb::rope(&k, cos, sin)?;
        Ok((q, k, v))
    }

    fn forward(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        cache: &mut KvCache,
        layer: usize,
    ) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        let (q, k, v) = self.qkv(x, cos, sin)?;
        let (k, v) = cache.append(layer, &k, &v)?;
        let out = causal_attention(&q, &k, &v, self.num_heads / self.num_kv_heads)?;
        self.output(out, b, l, x.dtype())
    }

    /// Several sequences in one forward (`x` `[1, T, hidden]`: `lens[i]` consecutive rows of sequence
    /// i, whose cache is `caches[i]` — one row for a decode step, a chunk for a prefill): the
    /// projections run batched, attention per sequence against its own keys, causal within its
    /// rows.
    fn forward_rows(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        caches: &mut [&mut KvCache],
        lens: &[usize],
        layer: usize,
    ) -> Result<Tensor> {
        let (b, rows, _) = x.dims3()?;
        let (q, k, v) = self.qkv(x, cos, sin)?;
        let n_rep = self.num_heads / self.num_kv_heads;
        let (mut keys, mut values) = (
            Vec::with_capacity(lens.len()),
            Vec::with_capacity(lens.len()),
        );
        let mut start = 0;
        for (cache, &len) in caches.iter_mut().zip(lens) {
            let (ki, vi) =
                cache.append(layer, &k.narrow(2, start, len)?, &v.narrow(2, start, len)?)?;
            keys.push(ki);
            values.push(vi);
            start += len;
        }
        // A step of decode rows only: one fused op over every sequence, already in o_proj's layout.
        if lens.iter().all(|&len| len == 1) {
            if let Some(out) = decode_attention_rows(&q, &keys, &values, n_rep) {
                return self.o_proj.forward(&out?.to_dtype(x.dtype())?);
            }
        }
        let mut outs = Vec::with_capacity(lens.len());
        let mut start = 0;
        for ((ki, vi), &len) in keys.iter().zip(&values).zip(lens) {
            outs.push(causal_attention(&q.narrow(2, start, len)?, ki, vi, n_rep)?);
            start += len;
        }
        self.output(Tensor::cat(&outs, 2)?, b, rows, x.dtype())
    }

    /// `[b, heads, l, d]` back to `[b, l, hidden]` through `o_proj`.
    fn output(&self, out: Tensor, b: usize, l: usize, dtype: DType) -> Result<Tensor> {
        let out = out
            .transpose(1, 2)?
            .reshape((b, l, self.num_heads * self.head_dim))?
            .to_dtype(dtype)?;
        self.o_proj.forward(&out)
    }
}

#[derive(Debug, Clone)]
struct Mlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
    /// `ACT2FN[hidden_act]` (silu in released checkpoints).
    act: candle_nn::Activation,
}

impl Mlp {
    fn new(cfg: &TextConfig, vb: VarBuilder, quant: Option<Quant>) -> Result<Self> {
        let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
        let q = |l| quantized(l, quant);
        Ok(Self {
            act: crate::config::parse_activation(&cfg.hidden_act)
                .map_err(|e| candle_core::Error::Msg(format!("text_config.hidden_act: {e}")))?,
            gate_proj: q(linear_no_bias(h, i, vb.pp("gate_proj"))?)?,
            up_proj: q(linear_no_bias(h, i, vb.pp("up_proj"))?)?,
            down_proj: q(linear_no_bias(i, h, vb.pp("down_proj"))?)?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // The gated product in f32: in bf16 it is one more rounding of the same magnitude.
        let gate = self
            .act
            .forward(&self.gate_proj.forward(x)?.to_dtype(DType::F32)?)?;
        let up = self.up_proj.forward(x)?.to_dtype(DType::F32)?;
        self.down_proj.forward(&(gate * up)?.to_dtype(x.dtype())?)
    }
}

#[derive(Debug, Clone)]
struct DecoderLayer {
    self_attn: Attention,
    mlp: Mlp,
    input_layernorm: RmsNorm,
    post_attention_layernorm: RmsNorm,
}

impl DecoderLayer {
    fn new(cfg: &TextConfig, vb: VarBuilder, quant: Option<Quant>) -> Result<Self> {
        Ok(Self {
            self_attn: Attention::new(cfg, vb.pp("self_attn"), quant)?,
            mlp: Mlp::new(cfg, vb.pp("mlp"), quant)?,
            input_layernorm: RmsNorm::new(
                cfg.hidden_size,
                cfg.rms_norm_eps,
                vb.pp("input_layernorm"),
            )?,
            post_attention_layernorm: RmsNorm::new(
                cfg.hidden_size,
                cfg.rms_norm_eps,
                vb.pp("post_attention_layernorm"),
            )?,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        cache: &mut KvCache,
        layer: usize,
    ) -> Result<Tensor> {
        self.around(x, |h| self.self_attn.forward(h, cos, sin, cache, layer))
    }

    /// [`DecoderLayer::forward`] for one new token of each of several sequences.
    fn forward_rows(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        caches: &mut [&mut KvCache],
        lens: &[usize],
        layer: usize,
    ) -> Result<Tensor> {
        self.around(x, |h| {
            self.self_attn
                .forward_rows(h, cos, sin, caches, lens, layer)
        })
    }

    /// Norms, residuals and the MLP around an attention.
    fn around(
        &self,
        x: &Tensor,
        attention: impl FnOnce(&Tensor) -> Result<Tensor>,
    ) -> Result<Tensor> {
        // The residual stream stays in f32 whatever the weight dtype: in bf16 its rounding at every
        // block is the largest error source, and it costs one conversion per block output.
        let h = self.input_layernorm.forward(x)?;
        let attn = attention(&h)?;
        let x = (x + attn.to_dtype(DType::F32)?)?;
        let h = self.post_attention_layernorm.forward(&x)?;
        x + self.mlp.forward(&h)?.to_dtype(DType::F32)?
    }
}

/// The decoder with its embedding and LM head.
#[derive(Debug, Clone)]
pub struct TextModel {
    embed_tokens: Embedding,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    lm_head: Linear,
    rotary: MultimodalRotary,
    cfg: TextConfig,
    dtype: DType,
    device: Device,
}

impl TextModel {
    /// `vb` is rooted at the thinker: the decoder is `model.*`, the head `lm_head`.
    pub fn new(cfg: &TextConfig, vb: VarBuilder) -> Result<Self> {
        Self::with_quant(cfg, vb, None)
    }

    /// With `quant`, each decoder projection and the LM head are quantized as they are read
    /// (`model::quant`); the embedding and the norms stay in floats.
    pub fn with_quant(cfg: &TextConfig, vb: VarBuilder, quant: Option<Quant>) -> Result<Self> {
        let vb_m = vb.pp("model");
        let embed_weight = vb_m
            .pp("embed_tokens")
            .get((cfg.vocab_size, cfg.hidden_size), "weight")?;
        let embed_tokens = Embedding::new(embed_weight.clone(), cfg.hidden_size);
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| DecoderLayer::new(cfg, vb_m.pp("layers").pp(i), quant))
            .collect::<Result<Vec<_>>>()?;
        let norm = RmsNorm::new(cfg.hidden_size, cfg.rms_norm_eps, vb_m.pp("norm"))?;
        // "lm_head present ⇒ untied": transformers 4.57 and 5 read tie_word_embeddings at different
        // config levels, the file is unambiguous.
        let lm_head = if vb.contains_tensor("lm_head.weight") {
            linear_no_bias(cfg.hidden_size, cfg.vocab_size, vb.pp("lm_head"))?
        } else {
            Linear::new(candle_nn::Linear::new(embed_weight, None))
        };
        let lm_head = quantized(lm_head, quant)?;
        Ok(Self {
            embed_tokens,
            layers,
            norm,
            lm_head,
            rotary: MultimodalRotary::new(cfg),
            cfg: cfg.clone(),
            dtype: vb.dtype(),
            device: vb.device().clone(),
        })
    }

    pub fn config(&self) -> &TextConfig {
        &self.cfg
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// How many of the decoder's matrices (projections and LM head) hold quantized blocks, of
    /// how many: with `--quant`, those whose input width is not a multiple of the block stay f32.
    pub fn quantized_matrices(&self) -> (usize, usize) {
        let all: Vec<&Linear> = self
            .layers
            .iter()
            .flat_map(|l| {
                let (a, m) = (&l.self_attn, &l.mlp);
                [
                    &a.q_proj,
                    &a.k_proj,
                    &a.v_proj,
                    &a.o_proj,
                    &m.gate_proj,
                    &m.up_proj,
                    &m.down_proj,
                ]
            })
            .chain(std::iter::once(&self.lm_head))
            .collect();
        let quantized = all.iter().filter(|l| l.quant().is_some()).count();
        (quantized, all.len())
    }

    pub fn new_cache(&self) -> KvCache {
        KvCache::new(self.layers.len(), 512)
    }

    /// Token embeddings `[1, L, hidden]` of `ids`.
    pub fn embed(&self, ids: &[u32]) -> Result<Tensor> {
        let ids = Tensor::new(ids, &self.device)?.unsqueeze(0)?;
        self.embed_tokens.forward(&ids)
    }

    /// Runs the decoder over `embeds` `[1, L, hidden]` at `positions`, appending to `cache`; returns
    /// the final-normed hidden states `[1, L, hidden]`.
    pub fn forward(
        &self,
        embeds: &Tensor,
        positions: &Positions3,
        cache: &mut KvCache,
    ) -> Result<Tensor> {
        let (_, l, _) = embeds.dims3()?;
        if positions.len() != l {
            candle_core::bail!("{} position ids for {l} tokens", positions.len())
        }
        let (cos, sin) = self.rotary.cos_sin(positions, DType::F32, &self.device)?;
        cache.reserve(l);
        let mut x = embeds.to_dtype(DType::F32)?;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(&x, &cos, &sin, cache, i)?;
        }
        cache.commit(l);
        self.norm.forward(&x)
    }

    /// Several sequences in one forward: `embeds` `[1, T, hidden]` holds `lens[i]` consecutive
    /// rows of sequence i (one new token for a decode step, a chunk of its prompt for a prefill),
    /// at the matching rows of `positions`, appended to `caches[i]`. Returns the final-normed
    /// hidden states `[1, T, hidden]`. The projections and MLPs run as one batched product (the
    /// weights are read once for all T rows; on AVX-512, up to `linear::GEMM_MAX_ROWS` rows, each
    /// row's result is the one it gets alone); attention runs per sequence.
    pub fn forward_segments(
        &self,
        embeds: &Tensor,
        positions: &Positions3,
        caches: &mut [&mut KvCache],
        lens: &[usize],
    ) -> Result<Tensor> {
        let (_, rows, _) = embeds.dims3()?;
        let total: usize = lens.iter().sum();
        if positions.len() != rows || caches.len() != lens.len() || total != rows {
            candle_core::bail!(
                "{} positions, {} caches and {} segments of {total} rows for {rows} rows",
                positions.len(),
                caches.len(),
                lens.len(),
            )
        }
        let (cos, sin) = self.rotary.cos_sin(positions, DType::F32, &self.device)?;
        for (cache, &len) in caches.iter_mut().zip(lens) {
            cache.reserve(len);
        }
        let mut x = embeds.to_dtype(DType::F32)?;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward_rows(&x, &cos, &sin, caches, lens, i)?;
        }
        for (cache, &len) in caches.iter_mut().zip(lens) {
            cache.commit(len);
        }
        self.norm.forward(&x)
    }

    /// Logits `[.., vocab]` (f32) of hidden states.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        self.lm_head.forward(hidden)?.to_dtype(DType::F32)
    }
}

/// Index of the largest value of a 1-D f32 tensor (greedy decoding).
pub fn argmax_last(logits: &Tensor) -> Result<u32> {
    logits.argmax(D::Minus1)?.to_scalar::<u32>()
}

/// `layer` in `quant` blocks, or as it is.
fn quantized(layer: Linear, quant: Option<Quant>) -> Result<Linear> {
    match quant {
        Some(q) => layer.quantized(q),
        None => Ok(layer),
    }
}
