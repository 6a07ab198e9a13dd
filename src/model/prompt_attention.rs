//! Attention of several new queries per head (a prompt, a prefill chunk, a batched step) on the
//! CPU: per kv group, the scores on `model::packed_gemm`, scaled and normalised in place by the
//! causal softmax of `fast_softmax`, then the weighted values on `model::packed_gemm` again.
//!
//! candle's batched matmuls ran these before (its GEMM, a zeroed output, and a contiguous copy of
//! the cached values): ~9 % of a plan request's time to first token on the mid thinker, with the
//! softmax (benches/RESULTS.md). The op order is the general path's (`model::attention`): scores
//! `q·k`, then × scale, softmax over the visible keys (`exp(s − max)`, summed, divided; hidden keys
//! exact zeros), then `Σ p·v`; only the summation order inside the products differs.

use std::borrow::Cow;

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};

use super::decode_attention::Operand;
use super::fast_softmax::causal_softmax_rows;
use super::packed_gemm;

/// `q` `[b, heads, rows, d]` at positions `offset..offset + rows` against `k`, `v`
/// `[b, kv_heads, offset + rows, d]` (cache views: rows of `d` contiguous), the query heads of kv
/// group `g` being `g·n_rep .. (g+1)·n_rep`. `None` where the op does not apply (not the CPU, not
/// f32, no AVX-512); the caller takes candle's ops.
pub fn prompt_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    offset: usize,
    n_rep: usize,
) -> Option<Result<Tensor>> {
    let applies = q.device().is_cpu()
        && packed_gemm::available()
        && [q, k, v].iter().all(|t| t.dtype() == DType::F32)
        && k.dims() == v.dims()
        && n_rep > 0;
    if !applies {
        return None;
    }
    Some(
        q.contiguous()
            .and_then(|q| q.apply_op3_no_bwd(k, v, &PromptAttention { n_rep, offset })),
    )
}

struct PromptAttention {
    n_rep: usize,
    offset: usize,
}

impl CustomOp3 for PromptAttention {
    fn name(&self) -> &'static str {
        "prompt-attention"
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
        let (b, heads, rows, d) = q_layout.shape().dims4()?;
        let (kb, kv_heads, total, kd) = k_layout.shape().dims4()?;
        if kb != b
            || kd != d
            || heads != kv_heads * self.n_rep
            || total != self.offset + rows
            || v_layout.shape() != k_layout.shape()
        {
            candle_core::bail!(
                "prompt attention: queries {:?} at offset {}, keys {:?}, values {:?}, {} per group",
                q_layout.shape(),
                self.offset,
                k_layout.shape(),
                v_layout.shape(),
                self.n_rep
            )
        }
        let (CpuStorage::F32(q), Some((q0, q1))) = (q_storage, q_layout.contiguous_offsets())
        else {
            candle_core::bail!("prompt attention: contiguous f32 queries only")
        };
        let q = &q[q0..q1];
        let k = Operand::new(k_storage, k_layout, self.name(), "k")?;
        let v = Operand::new(v_storage, v_layout, self.name(), "v")?;
        let scale = (1.0 / (d as f64).sqrt()) as f32;
        let group = self.n_rep * rows * d;
        let mut out = Vec::with_capacity(b * heads * rows * d);
        for batch in 0..b {
            for g in 0..kv_heads {
                let start = (batch * kv_heads + g) * group;
                let (keys, values) = (
                    rows_of(&k, batch, g, total, d),
                    rows_of(&v, batch, g, total, d),
                );
                let missing = || candle_core::Error::Msg("prompt attention: no AVX-512".into());
                let mut scores = packed_gemm::matmul_t(&q[start..start + group], &keys, total, d)
                    .ok_or_else(missing)?;
                causal_softmax_rows(&mut scores, total, scale, self.offset + 1, rows);
                out.extend(packed_gemm::matmul(&scores, &values, total, d).ok_or_else(missing)?);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, heads, rows, d))))
    }
}

/// The `count` rows of kv head `head` of sequence `batch`, `[count, d]`: borrowed where the cache
/// holds them back to back, else copied.
fn rows_of<'a>(
    op: &Operand<'a>,
    batch: usize,
    head: usize,
    count: usize,
    d: usize,
) -> Cow<'a, [f32]> {
    if op.row_stride == d || count <= 1 {
        let at = op.start + batch * op.batch_stride + head * op.head_stride;
        Cow::Borrowed(&op.data[at..at + count * d])
    } else {
        Cow::Owned(
            (0..count)
                .flat_map(|r| op.row_in(batch, head, r, d))
                .copied()
                .collect(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor_util::rel_l2;
    use candle_core::Device;

    #[test]
    fn matches_the_general_path_on_cache_views_after_a_prefix() -> Result<()> {
        if !packed_gemm::available() {
            return Ok(());
        }
        let dev = Device::Cpu;
        // (batch, heads, kv, rows, offset, d): a prompt, a chunk after a cached prefix, one query
        // per sequence of a batch.
        for (b, heads, kv, rows, offset, d) in [
            (1, 4, 2, 37, 0, 16),
            (1, 8, 2, 20, 45, 64),
            (3, 2, 1, 1, 9, 8),
        ] {
            let cap = offset + rows + 5;
            let q = Tensor::randn(0f32, 1., (b, heads, rows, d), &dev)?;
            // Views into a larger cache, as `KvCache` hands them out.
            let k = Tensor::randn(0f32, 1., (b, kv, cap, d), &dev)?.narrow(2, 0, offset + rows)?;
            let v = Tensor::randn(0f32, 1., (b, kv, cap, d), &dev)?.narrow(2, 0, offset + rows)?;
            let got = prompt_attention(&q, &k, &v, offset, heads / kv).expect("applies")?;
            let want = crate::model::attention::attend_by_candle(&q, &k, &v, offset, heads / kv)?;
            assert_eq!(got.dims(), want.dims());
            let err = rel_l2(&got, &want)?;
            assert!(
                err < 1e-5,
                "b {b} heads {heads} rows {rows} offset {offset}: {err}"
            );
        }
        Ok(())
    }
}
