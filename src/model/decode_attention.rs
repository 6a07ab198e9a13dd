//! Attention of one new query per head against the cached keys (a decode step), fused on the CPU.
//!
//! The general path (`model::attention::attend`) makes four candle ops of it: the scores' matmul, a
//! softmax into a fresh buffer, a contiguous copy of the whole cached `V` (the cache is a strided
//! view of a larger buffer) and the second matmul. At eight sequences per step that was ~11 % of
//! the server's samples on the mid thinker for ~2 % of its arithmetic (benches/RESULTS.md). Here
//! each head reads its kv group's keys and values where the cache holds them, once.
//!
//! The op order is the general path's: scores `q·k` then scaled, softmax as candle's
//! (`exp(s − max)`, summed, divided), then `Σ p·v`; only the summation order inside the dot products
//! differs. Each sequence is computed alone, so a token's result does not depend on the batch.

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Keys × heads from which the heads are split over threads (below, a layer's attention is a few
/// microseconds and a parallel loop costs more than it saves; 16 heads over 128 keys is ~10 µs).
const PARALLEL_SCORES: usize = 1 << 11;

/// `q` `[1, heads, 1, d]` against `k`, `v` `[1, kv_heads, total, d]` (a cache view: rows of `d`
/// contiguous), the query heads of kv group `g` being `g·n_rep .. (g+1)·n_rep`. `None` where the
/// fused op does not apply (not the CPU, not f32, several queries or a batch); the caller takes the
/// general path.
pub fn decode_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    n_rep: usize,
) -> Option<Result<Tensor>> {
    let applies = q.device().is_cpu()
        && [q, k, v].iter().all(|t| t.dtype() == DType::F32)
        && matches!(q.dims4(), Ok((1, _, 1, _)))
        && matches!(k.dims4(), Ok((1, ..)))
        && k.dims() == v.dims()
        && n_rep > 0;
    if !applies {
        return None;
    }
    let d = q.dim(3).ok()?;
    let scale = 1.0 / (d as f64).sqrt();
    Some(q.apply_op3_no_bwd(k, v, &DecodeAttention { n_rep, scale }))
}

struct DecodeAttention {
    n_rep: usize,
    scale: f64,
}

/// A `[b, heads, rows, d]` operand (rows of `d` contiguous): its data, the start of sequence 0's
/// head 0, the steps between sequences, heads and rows. Also `model::prompt_attention`'s.
pub(super) struct Operand<'a> {
    pub(super) data: &'a [f32],
    pub(super) start: usize,
    pub(super) batch_stride: usize,
    pub(super) head_stride: usize,
    pub(super) row_stride: usize,
}

impl<'a> Operand<'a> {
    pub(super) fn new(
        storage: &'a CpuStorage,
        layout: &Layout,
        op: &str,
        name: &str,
    ) -> Result<Self> {
        let CpuStorage::F32(data) = storage else {
            candle_core::bail!("{op}: {name} is not f32")
        };
        let stride = layout.stride();
        if stride.len() != 4 || stride[3] != 1 {
            candle_core::bail!("{op}: {name} has strides {stride:?}")
        }
        Ok(Self {
            data,
            start: layout.start_offset(),
            batch_stride: stride[0],
            head_stride: stride[1],
            row_stride: stride[2],
        })
    }

    /// Row `row` of head `head` of sequence 0 (`d` values).
    fn row(&self, head: usize, row: usize, d: usize) -> &'a [f32] {
        self.row_in(0, head, row, d)
    }

    /// Row `row` of head `head` of sequence `batch` (`d` values).
    pub(super) fn row_in(&self, batch: usize, head: usize, row: usize, d: usize) -> &'a [f32] {
        let at = self.start
            + batch * self.batch_stride
            + head * self.head_stride
            + row * self.row_stride;
        &self.data[at..at + d]
    }
}

impl CustomOp3 for DecodeAttention {
    fn name(&self) -> &'static str {
        "decode-attention"
    }

    fn cpu_fwd(
        &self,
        q_storage: &CpuStorage,
        q_layout: &Layout,
        k_storage: &CpuStorage,
        k_layout: &Layout,
        v_storage: &CpuStorage,
        v_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, heads, _, d) = q_layout.shape().dims4()?;
        let (_, kv_heads, total, _) = k_layout.shape().dims4()?;
        if heads != kv_heads * self.n_rep || v_layout.shape() != k_layout.shape() {
            candle_core::bail!(
                "decode attention: {heads} query heads, {kv_heads} kv heads × {} and values {:?}",
                self.n_rep,
                v_layout.shape()
            )
        }
        let q = Operand::new(q_storage, q_layout, self.name(), "q")?;
        let k = Operand::new(k_storage, k_layout, self.name(), "k")?;
        let v = Operand::new(v_storage, v_layout, self.name(), "v")?;
        let mut out = vec![0f32; heads * d];
        let head = |h: usize, out: &mut [f32]| {
            let g = h / self.n_rep;
            let rows = Rows {
                k: &k,
                v: &v,
                head: g,
                total,
                d,
            };
            attend_head(q.row(h, 0, d), &rows, self.scale, out);
        };
        if total * heads >= PARALLEL_SCORES {
            out.par_chunks_mut(d)
                .enumerate()
                .for_each(|(h, o)| head(h, o));
        } else {
            out.chunks_mut(d).enumerate().for_each(|(h, o)| head(h, o));
        }
        Ok((CpuStorage::F32(out), Shape::from((1, heads, 1, d))))
    }
}

/// The cached keys and values of one kv head.
struct Rows<'a> {
    k: &'a Operand<'a>,
    v: &'a Operand<'a>,
    head: usize,
    total: usize,
    d: usize,
}

/// One query head: `out = softmax(scale · q·kⱼ) · V`, on AVX-512 where the CPU has it (the build
/// targets baseline x86-64, so the compiler vectorises for it only inside a function that enables
/// the feature).
fn attend_head(q: &[f32], rows: &Rows, scale: f64, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F (checked above); the body is safe code.
            return unsafe { attend_head_avx512(q, rows, scale, out) };
        }
    }
    attend_head_body(q, rows, scale, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn attend_head_avx512(q: &[f32], rows: &Rows, scale: f64, out: &mut [f32]) {
    attend_head_body(q, rows, scale, out)
}

#[inline(always)]
fn attend_head_body(q: &[f32], rows: &Rows, scale: f64, out: &mut [f32]) {
    let (g, d) = (rows.head, rows.d);
    let mut scores: Vec<f32> = (0..rows.total)
        .map(|j| (dot(q, rows.k.row(g, j, d)) as f64 * scale) as f32)
        .collect();
    softmax(&mut scores);
    for (j, &p) in scores.iter().enumerate() {
        for (o, &x) in out.iter_mut().zip(rows.v.row(g, j, d)) {
            *o += p * x;
        }
    }
}

/// `Σ a·b` in 16 lanes (vectorised by the compiler), then the lanes summed.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0f32; 16];
    let mut chunks_a = a.chunks_exact(16);
    let mut chunks_b = b.chunks_exact(16);
    for (x, y) in (&mut chunks_a).zip(&mut chunks_b) {
        for i in 0..16 {
            lanes[i] += x[i] * y[i];
        }
    }
    let tail: f32 = chunks_a
        .remainder()
        .iter()
        .zip(chunks_b.remainder())
        .map(|(x, y)| x * y)
        .sum();
    // Halving, not lane after lane: a serial sum of 16 lanes per key cost more than the products.
    for width in [8, 4, 2, 1] {
        for i in 0..width {
            lanes[i] += lanes[i + width];
        }
    }
    lanes[0] + tail
}

/// candle's `softmax_last_dim` on one row, in place.
#[inline(always)]
fn softmax(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for s in row.iter_mut() {
        *s = (*s - max).exp();
    }
    let sum: f32 = row.iter().sum();
    for s in row.iter_mut() {
        *s /= sum;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor_util::rel_l2;
    use candle_core::Device;

    #[test]
    fn equals_the_general_path_on_a_cache_view() -> Result<()> {
        let dev = Device::Cpu;
        // (heads, kv heads, cached keys, d): GQA and MHA, a few keys and enough for the threads.
        for (heads, kv, total, d) in [(4, 2, 7, 8), (16, 4, 300, 64), (8, 8, 2100, 16)] {
            let q = Tensor::randn(0f32, 1., (1, heads, 1, d), &dev)?;
            // The cache's layout: a larger buffer, narrowed along the sequence.
            let k_buf = Tensor::randn(0f32, 1., (1, kv, total + 5, d), &dev)?;
            let v_buf = Tensor::randn(0f32, 1., (1, kv, total + 5, d), &dev)?;
            let (k, v) = (k_buf.narrow(2, 0, total)?, v_buf.narrow(2, 0, total)?);
            assert!(!k.is_contiguous());
            let n_rep = heads / kv;
            let got = decode_attention(&q, &k, &v, n_rep).expect("applies")?;
            let want = crate::model::attention::causal_attention_general(&q, &k, &v, n_rep)?;
            assert_eq!(got.dims(), want.dims());
            let err = rel_l2(&got, &want)?;
            // Only the summation order differs: f32 sums of ~2000 products drift by ~1e-6.
            assert!(err < 1e-5, "heads {heads} kv {kv} total {total}: {err}");
        }
        Ok(())
    }

    #[test]
    fn does_not_apply_to_several_queries_or_other_dtypes() -> Result<()> {
        let dev = Device::Cpu;
        let k = Tensor::zeros((1, 2, 5, 8), DType::F32, &dev)?;
        let q2 = Tensor::zeros((1, 4, 2, 8), DType::F32, &dev)?;
        assert!(decode_attention(&q2, &k, &k, 2).is_none());
        let q = Tensor::zeros((1, 4, 1, 8), DType::F64, &dev)?;
        assert!(decode_attention(&q, &k, &k, 2).is_none());
        Ok(())
    }
}
