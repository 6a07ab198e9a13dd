//! The vision tower of the thinker (`thinker.visual.*`; transformers' `modeling_qwen2_5_omni.py::
//! Qwen2_5OmniVisionEncoder`): patch embedding, 2-D rotary, window attention with the full-attention
//! blocks of `fullatt_block_indexes`, RMSNorm, SwiGLU MLP with biases, and the 2×2 patch merger.
//!
//! Attention is block-diagonal: every block attends within segments (one per frame, or one per
//! window). Segments of equal length are batched into one matmul, so the ~100 windows of a camera
//! image cost a handful of kernel calls rather than one each.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{RmsNorm, VarBuilder};

use super::fast_softmax;
use super::linear::{linear, Linear};
use super::vision_windows::{frame_segments, rotary_positions, window_layout, Segment};
use crate::config::VisionConfig;

#[derive(Debug, thiserror::Error)]
pub enum VisionEncoderError {
    #[error("vision encoder weights: {0}")]
    Weights(#[source] candle_core::Error),
    #[error("vision encoder input: {0}")]
    Input(String),
    #[error("vision encoder: {0}")]
    Candle(#[from] candle_core::Error),
}

type Result<T> = std::result::Result<T, VisionEncoderError>;

/// RMSNorm epsilon of the vision blocks and the merger (hard-coded in the reference).
const RMS_EPS: f64 = 1e-6;
/// Largest attention-score tensor computed at once (elements); longer segments are split by queries.
const SCORE_BUDGET: usize = 32 * 1024 * 1024;

struct Attention {
    /// q, k and v projections stacked into one (3·hidden, hidden) matmul.
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    head_dim: usize,
}

impl Attention {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let h = cfg.hidden_size;
        let (mut weights, mut biases) = (Vec::new(), Vec::new());
        for name in ["q", "k", "v"] {
            weights.push(vb.pp(name).get((h, h), "weight")?);
            biases.push(vb.pp(name).get(h, "bias")?);
        }
        let qkv = Linear::from_weight(Tensor::cat(&weights, 0)?, Some(Tensor::cat(&biases, 0)?));
        Ok(Self {
            qkv,
            proj: linear(h, h, vb.pp("proj"))?,
            num_heads: cfg.num_heads,
            head_dim: cfg.head_dim(),
        })
    }

    fn forward(&self, x: &Tensor, rope: &Rope, plan: &SegmentPlan) -> Result<Tensor> {
        let n = x.dim(0)?;
        let hidden = self.num_heads * self.head_dim;
        let qkv = self.qkv.forward(x)?;
        let split = |i: usize| -> candle_core::Result<Tensor> {
            qkv.narrow(1, i * hidden, hidden)?
                .reshape((1, n, self.num_heads, self.head_dim))
        };
        let q = rope.apply(&split(0)?)?.squeeze(0)?;
        let k = rope.apply(&split(1)?)?.squeeze(0)?;
        let v = split(2)?.squeeze(0)?;
        let scale = (self.head_dim as f64).powf(-0.5);
        let mut outputs = Vec::with_capacity(plan.groups.len());
        for group in &plan.groups {
            let take = |t: &Tensor| -> candle_core::Result<Tensor> {
                let rows = match &group.rows {
                    Some(idx) => t.index_select(idx, 0)?,
                    None => t.narrow(0, group.first_row, group.count * group.len)?,
                };
                rows.reshape((group.count, group.len, self.num_heads, self.head_dim))?
                    .transpose(1, 2)?
                    .contiguous()
            };
            let out = attend(&(take(&q)? * scale)?, &take(&k)?, &take(&v)?)?;
            outputs.push(
                out.transpose(1, 2)?
                    .reshape((group.count * group.len, hidden))?,
            );
        }
        let mut out = if outputs.len() == 1 {
            outputs.pop().expect("one group")
        } else {
            Tensor::cat(&outputs, 0)?
        };
        if let Some(restore) = &plan.restore {
            out = out.index_select(restore, 0)?;
        }
        Ok(self.proj.forward(&out)?)
    }
}

/// softmax(q kᵀ) v over (segments, heads, len, head_dim), `q` already scaled; the softmax is
/// taken in f32 as the reference does. Long segments are split into query chunks.
fn attend(q: &Tensor, k: &Tensor, v: &Tensor) -> candle_core::Result<Tensor> {
    let (g, h, l, _) = q.dims4()?;
    // A contiguous kᵀ is reused by every query chunk and multiplies faster than the strided view.
    let kt = k.t()?.contiguous()?;
    let chunk = (SCORE_BUDGET / (g * h * l).max(1)).clamp(1, l);
    let mut parts = Vec::with_capacity(l.div_ceil(chunk));
    for start in (0..l).step_by(chunk) {
        let qc = q.narrow(2, start, chunk.min(l - start))?;
        let dtype = qc.dtype();
        let scores = qc.matmul(&kt)?.to_dtype(DType::F32)?;
        let probs = fast_softmax::softmax_last_dim(scores)?.to_dtype(dtype)?;
        parts.push(probs.matmul(v)?);
    }
    if parts.len() == 1 {
        Ok(parts.pop().expect("one part"))
    } else {
        Tensor::cat(&parts, 2)
    }
}

/// Equal-length segments batched together; rows are gathered when the group is not one contiguous
/// run, and `restore` puts the concatenated group outputs back into sequence order.
struct SegmentPlan {
    groups: Vec<SegmentGroup>,
    restore: Option<Tensor>,
}

struct SegmentGroup {
    len: usize,
    count: usize,
    first_row: usize,
    rows: Option<Tensor>,
}

impl SegmentPlan {
    fn new(segments: &[Segment], device: &Device) -> candle_core::Result<Self> {
        let mut by_len: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
        for s in segments {
            by_len.entry(s.len).or_default().push(s.start);
        }
        let mut groups = Vec::with_capacity(by_len.len());
        let mut order: Vec<u32> = Vec::new();
        for (len, starts) in by_len {
            let contiguous = starts.windows(2).all(|w| w[1] == w[0] + len);
            let rows: Vec<u32> = starts
                .iter()
                .flat_map(|&s| (s..s + len).map(|r| r as u32))
                .collect();
            let gather = if contiguous {
                None
            } else {
                Some(Tensor::new(rows.as_slice(), device)?)
            };
            order.extend_from_slice(&rows);
            groups.push(SegmentGroup {
                len,
                count: starts.len(),
                first_row: starts[0],
                rows: gather,
            });
        }
        let in_order = order.iter().enumerate().all(|(i, &r)| i as u32 == r);
        let restore = if in_order {
            None
        } else {
            let mut restore = vec![0u32; order.len()];
            for (pos, &row) in order.iter().enumerate() {
                restore[row as usize] = pos as u32;
            }
            Some(Tensor::new(restore.as_slice(), device)?)
        };
        Ok(Self { groups, restore })
    }
}

/// cos/sin of the 2-D rotary embedding per (window-ordered) patch row, (rows, head_dim/2).
struct Rope {
    cos: Tensor,
    sin: Tensor,
}

impl Rope {
    /// `Qwen2_5OmniVisionRotaryEmbedding`: inv_freq = θ^(−2i/(head_dim/2)) for i < head_dim/4, angles
    /// [h·inv, w·inv], computed in f32 as the reference does.
    fn new(
        positions: &[[u32; 2]],
        head_dim: usize,
        theta: f32,
        device: &Device,
    ) -> candle_core::Result<Self> {
        let spatial = head_dim / 2;
        let inv_freq: Vec<f32> = (0..spatial)
            .step_by(2)
            .map(|i| 1.0 / theta.powf(i as f32 / spatial as f32))
            .collect();
        let mut angles = Vec::with_capacity(positions.len() * spatial);
        for &[h, w] in positions {
            angles.extend(inv_freq.iter().map(|f| h as f32 * f));
            angles.extend(inv_freq.iter().map(|f| w as f32 * f));
        }
        let (cos, sin): (Vec<f32>, Vec<f32>) = angles.iter().map(|a| (a.cos(), a.sin())).unzip();
        let shape = (positions.len(), spatial);
        Ok(Self {
            cos: Tensor::from_vec(cos, shape, device)?,
            sin: Tensor::from_vec(sin, shape, device)?,
        })
    }

    /// Rotate-half rope on (1, rows, heads, head_dim), in f32 whatever the model dtype.
    fn apply(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dtype = x.dtype();
        let x = x.to_dtype(DType::F32)?.contiguous()?;
        candle_nn::rotary_emb::rope_thd(&x, &self.cos, &self.sin)?.to_dtype(dtype)
    }
}

struct Mlp {
    /// gate and up projections stacked into one (2·intermediate, hidden) matmul.
    gate_up: Linear,
    down: Linear,
    intermediate: usize,
    /// `ACT2FN[hidden_act]` (silu in released checkpoints).
    act: candle_nn::Activation,
}

impl Mlp {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
        let gate = vb.pp("gate_proj");
        let up = vb.pp("up_proj");
        let weight = Tensor::cat(&[gate.get((i, h), "weight")?, up.get((i, h), "weight")?], 0)?;
        let bias = Tensor::cat(&[gate.get(i, "bias")?, up.get(i, "bias")?], 0)?;
        Ok(Self {
            gate_up: Linear::from_weight(weight, Some(bias)),
            down: linear(i, h, vb.pp("down_proj"))?,
            intermediate: i,
            act: crate::config::parse_activation(&cfg.hidden_act)
                .map_err(|e| candle_core::Error::Msg(format!("vision_config.hidden_act: {e}")))?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let gate_up = self.gate_up.forward(x)?;
        let gate = self
            .act
            .forward(&gate_up.narrow(1, 0, self.intermediate)?)?;
        let up = gate_up.narrow(1, self.intermediate, self.intermediate)?;
        self.down.forward(&(gate * up)?)
    }
}

struct Block {
    norm1: RmsNorm,
    norm2: RmsNorm,
    attn: Attention,
    mlp: Mlp,
    full_attention: bool,
}

impl Block {
    fn forward(
        &self,
        x: &Tensor,
        rope: &Rope,
        full: &SegmentPlan,
        windows: &SegmentPlan,
    ) -> Result<Tensor> {
        let plan = if self.full_attention { full } else { windows };
        let x = (x + self.attn.forward(&self.norm1.forward(x)?, rope, plan)?)?;
        Ok((&x + self.mlp.forward(&self.norm2.forward(&x)?)?)?)
    }
}

/// `Qwen2_5OmniPatchMerger`: RMSNorm, then merge² consecutive patches → Linear → GELU(erf) → Linear.
struct Merger {
    ln_q: RmsNorm,
    fc1: Linear,
    fc2: Linear,
    merged: usize,
}

impl Merger {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = self.ln_q.forward(x)?;
        let rows = x.elem_count() / self.merged;
        let x = self
            .fc1
            .forward(&x.reshape((rows, self.merged))?)?
            .gelu_erf()?;
        self.fc2.forward(&x)
    }
}

/// The vision encoder; `forward` turns processor patches into merged tokens at the text width.
pub struct VisionEncoder {
    patch_embed: Linear,
    blocks: Vec<Block>,
    merger: Merger,
    cfg: VisionConfig,
    dtype: DType,
    device: Device,
}

impl VisionEncoder {
    /// Loads the weights under `vb` (the `thinker.visual` prefix of a checkpoint).
    pub fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        Self::load(cfg, vb).map_err(VisionEncoderError::Weights)
    }

    fn load(cfg: &VisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let (h, p, t, c) = (
            cfg.hidden_size,
            cfg.patch_size,
            cfg.temporal_patch_size,
            cfg.in_channels,
        );
        // Conv3d with kernel = stride = (T, P, P) and no bias ≡ a Linear over the C·T·P·P row.
        let patch_embed = vb
            .pp("patch_embed")
            .pp("proj")
            .get((h, c, t, p, p), "weight")?
            .reshape((h, c * t * p * p))?;
        let patch_embed = Linear::from_weight(patch_embed, None);
        let rms = |vb: VarBuilder| candle_nn::rms_norm(h, RMS_EPS, vb);
        let blocks = (0..cfg.depth)
            .map(|i| {
                let vb = vb.pp("blocks").pp(i);
                Ok(Block {
                    norm1: rms(vb.pp("norm1"))?,
                    norm2: rms(vb.pp("norm2"))?,
                    attn: Attention::new(cfg, vb.pp("attn"))?,
                    mlp: Mlp::new(cfg, vb.pp("mlp"))?,
                    full_attention: cfg.fullatt_block_indexes.contains(&i),
                })
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let merged = h * cfg.spatial_merge_size * cfg.spatial_merge_size;
        let vm = vb.pp("merger");
        let merger = Merger {
            ln_q: rms(vm.pp("ln_q"))?,
            fc1: linear(merged, merged, vm.pp("mlp").pp(0))?,
            fc2: linear(merged, cfg.out_hidden_size, vm.pp("mlp").pp(2))?,
            merged,
        };
        Ok(Self {
            patch_embed,
            blocks,
            merger,
            cfg: cfg.clone(),
            dtype: vb.dtype(),
            device: vb.device().clone(),
        })
    }

    pub fn config(&self) -> &VisionConfig {
        &self.cfg
    }

    /// Patches (rows, C·T·P·P) of one or more images or videos with their `grid_thw` → merged tokens
    /// (rows / merge², out_hidden_size), in the processor's order (merge-block raster per frame).
    pub fn forward(&self, pixel_values: &Tensor, grid_thw: &[[usize; 3]]) -> Result<Tensor> {
        self.check_input(pixel_values, grid_thw)?;
        let merge = self.cfg.spatial_merge_size;
        let unit = merge * merge;
        let layout = window_layout(grid_thw, merge, self.cfg.window_size, self.cfg.patch_size);
        let permutation = layout.row_permutation(unit);
        let positions = rotary_positions(grid_thw, merge);
        let windowed: Vec<[u32; 2]> = permutation.iter().map(|&r| positions[r as usize]).collect();
        let rope = Rope::new(
            &windowed,
            self.cfg.head_dim(),
            self.cfg.rope_theta() as f32,
            &self.device,
        )?;
        // Window order keeps every frame in its own row range, so frame segments apply unchanged.
        let full = SegmentPlan::new(&frame_segments(grid_thw), &self.device)?;
        let windows = SegmentPlan::new(&layout.segments, &self.device)?;

        let x = pixel_values
            .to_device(&self.device)?
            .to_dtype(self.dtype)?
            .apply(&self.patch_embed)?;
        let mut x = x.index_select(&Tensor::new(permutation.as_slice(), &self.device)?, 0)?;
        for block in &self.blocks {
            x = block.forward(&x, &rope, &full, &windows)?;
        }
        let merged = self.merger.forward(&x)?;
        let reverse = Tensor::new(layout.reverse_index().as_slice(), &self.device)?;
        Ok(merged.index_select(&reverse, 0)?)
    }

    fn check_input(&self, pixel_values: &Tensor, grid_thw: &[[usize; 3]]) -> Result<()> {
        let c = &self.cfg;
        let row_len = c.in_channels * c.temporal_patch_size * c.patch_size * c.patch_size;
        let (rows, len) = pixel_values.dims2().map_err(|_| {
            VisionEncoderError::Input(format!(
                "pixel_values must be 2-D, got {:?}",
                pixel_values.shape()
            ))
        })?;
        if len != row_len {
            return Err(VisionEncoderError::Input(format!(
                "pixel_values rows have {len} values, the config needs C·T·P·P = {row_len}"
            )));
        }
        if grid_thw.is_empty() {
            return Err(VisionEncoderError::Input("grid_thw is empty".into()));
        }
        let m = c.spatial_merge_size;
        if let Some(g) = grid_thw
            .iter()
            .find(|g| g.contains(&0) || g[1] % m != 0 || g[2] % m != 0)
        {
            return Err(VisionEncoderError::Input(format!(
                "grid {g:?} must be positive with h and w multiples of spatial_merge_size {m}"
            )));
        }
        let expected: usize = grid_thw.iter().map(|g| g[0] * g[1] * g[2]).sum();
        if rows != expected {
            return Err(VisionEncoderError::Input(format!(
                "pixel_values has {rows} rows, grid_thw {grid_thw:?} needs {expected}"
            )));
        }
        Ok(())
    }
}
