//! Causal self-attention of the text decoder with memory linear in the prompt (on the CPU a decode
//! step's single query takes the fused `model::decode_attention`, several queries
//! `model::prompt_attention`).
//!
//! Transformers' eager path (and this decoder before) builds the whole `[heads, L, L]` score matrix and
//! an `[L, L]` mask: a 65 k-token prompt needs tens of GB. Here the queries go in chunks whose score
//! tensor stays under [`SCORE_BUDGET`] elements; each chunk is scored only against the keys it may see
//! (the cached ones and those up to its last row), with a causal mask for that chunk alone, shared by
//! the query heads of a kv group rather than copied per head. Masked keys contribute exact zeros, so a
//! chunk's rows equal the unchunked ones up to the summation order of the products.
//!
//! On a CPU without AVX-512 the scores are scaled and normalised by the causal in-place softmax of
//! `fast_softmax`, which skips the masked keys instead of adding −∞ to them (Cephes `expf`, ≈1 ulp
//! from libm's): no mask is built and the score tensor is not copied. Other devices take the eager
//! op order (scale, additive mask, candle's softmax).

use candle_core::{Device, Result, Tensor};

use super::decode_attention::decode_attention;
use super::fast_softmax::{causal_softmax_last_dim, supports_in_place};
use super::prompt_attention::prompt_attention;

/// Largest attention-score tensor (elements) computed at once: 32 MiB of f32. The softmax and the
/// masked copy make the transient about three times that.
pub const SCORE_BUDGET: usize = 1 << 23;

/// Scaled dot-product attention of `l` new queries after `offset` cached positions.
///
/// `q` is `[b, heads, l, d]`; `k` and `v` are `[b, kv_heads, offset + l, d]` (the cache with the new
/// rows appended); the query heads of kv group `g` are `g·n_rep .. (g+1)·n_rep` (repeat_kv's order).
/// Returns `[b, heads, l, d]`.
pub fn causal_attention(q: &Tensor, k: &Tensor, v: &Tensor, n_rep: usize) -> Result<Tensor> {
    // A decode step's single query: the fused op where it applies.
    if let Some(out) = decode_attention(q, k, v, n_rep) {
        return out;
    }
    causal_attention_general(q, k, v, n_rep)
}

/// [`causal_attention`] by candle ops, for any number of queries.
pub(crate) fn causal_attention_general(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    n_rep: usize,
) -> Result<Tensor> {
    let (b, heads, l, _) = q.dims4()?;
    let total = k.dim(2)?;
    if total < l {
        candle_core::bail!("{total} cached keys for {l} queries");
    }
    let offset = total - l;
    let chunk = query_chunk(b * heads, total, l);
    if chunk == l {
        return attend(q, k, v, offset, n_rep);
    }
    let mut parts = Vec::with_capacity(l.div_ceil(chunk));
    for start in (0..l).step_by(chunk) {
        let rows = chunk.min(l - start);
        let keys = offset + start + rows;
        let qc = q.narrow(2, start, rows)?;
        parts.push(attend(
            &qc,
            &k.narrow(2, 0, keys)?,
            &v.narrow(2, 0, keys)?,
            offset + start,
            n_rep,
        )?);
    }
    Tensor::cat(&parts, 2)
}

/// Query rows per chunk so that `score_rows × keys` stays within the budget (at least one row).
fn query_chunk(score_rows_per_query: usize, keys: usize, l: usize) -> usize {
    (SCORE_BUDGET / (score_rows_per_query * keys).max(1)).clamp(1, l.max(1))
}

/// One chunk: `q` `[b, heads, rows, d]` at positions `offset..offset+rows` against `k`/`v`
/// `[b, kv, offset+rows, d]`. On an AVX-512 CPU the fused `model::prompt_attention`.
fn attend(q: &Tensor, k: &Tensor, v: &Tensor, offset: usize, n_rep: usize) -> Result<Tensor> {
    if let Some(out) = prompt_attention(q, k, v, offset, n_rep) {
        return out;
    }
    attend_by_candle(q, k, v, offset, n_rep)
}

/// [`attend`] by candle ops, on any device.
pub(crate) fn attend_by_candle(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    offset: usize,
    n_rep: usize,
) -> Result<Tensor> {
    let (b, heads, rows, d) = q.dims4()?;
    let kv_heads = heads / n_rep;
    // GQA without materialising repeated K/V: the n_rep query heads of a kv group are contiguous,
    // so they become n_rep·rows rows against that group's keys.
    let q = q.contiguous()?.reshape((b, kv_heads, n_rep * rows, d))?;
    let scale = 1.0 / (d as f64).sqrt();
    let att = q.matmul(&k.t()?)?;
    let att = if supports_in_place(&att) {
        causal_softmax_last_dim(att, scale as f32, offset + 1, rows)?
    } else if rows > 1 {
        let att = (att * scale)?;
        let mask = causal_mask(rows, offset, n_rep, q.device())?;
        candle_nn::ops::softmax_last_dim(&att.broadcast_add(&mask)?)?
    } else {
        candle_nn::ops::softmax_last_dim(&(att * scale)?)?
    };
    let out = att.matmul(&v.contiguous()?)?; // [b, kv, n_rep·rows, d]
    out.reshape((b, heads, rows, d))
}

/// Additive causal mask `[n_rep·rows, offset+rows]` for `rows` queries after `offset` cached keys,
/// its rows repeated for the n_rep query heads of a kv group.
fn causal_mask(rows: usize, offset: usize, n_rep: usize, device: &Device) -> Result<Tensor> {
    let keys = offset + rows;
    let mut block = Vec::with_capacity(rows * keys);
    for i in 0..rows {
        let visible = offset + i + 1;
        block.extend(std::iter::repeat_n(0f32, visible));
        block.extend(std::iter::repeat_n(f32::NEG_INFINITY, keys - visible));
    }
    let data = block.repeat(n_rep);
    Tensor::from_vec(data, (n_rep * rows, keys), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor_util::rel_l2;
    use candle_core::DType;

    /// The eager reference: the whole score matrix, keys repeated per head, one mask.
    fn eager(q: &Tensor, k: &Tensor, v: &Tensor, n_rep: usize) -> Result<Tensor> {
        let (_, _, l, d) = q.dims4()?;
        let total = k.dim(2)?;
        let rep = |t: &Tensor| -> Result<Tensor> {
            let (b, kv, n, d) = t.dims4()?;
            t.unsqueeze(2)?
                .broadcast_as((b, kv, n_rep, n, d))?
                .reshape((b, kv * n_rep, n, d))
        };
        let (k, v) = (rep(k)?, rep(v)?);
        let mask: Vec<f32> = (0..l)
            .flat_map(|i| {
                (0..total).map(move |j| {
                    if j > total - l + i {
                        f32::NEG_INFINITY
                    } else {
                        0.0
                    }
                })
            })
            .collect();
        let mask = Tensor::from_vec(mask, (l, total), q.device())?;
        let att = (q.matmul(&k.t()?)? / (d as f64).sqrt())?.broadcast_add(&mask)?;
        candle_nn::ops::softmax_last_dim(&att)?.matmul(&v)
    }

    #[test]
    fn chunked_equals_eager_with_and_without_a_cached_prefix() -> Result<()> {
        let dev = Device::Cpu;
        // (heads, kv, l, offset): one chunk only, and many chunks (budget / (heads·keys) rows each).
        for (heads, kv, l, offset) in [(4, 2, 7, 0), (2, 1, 3000, 0), (4, 4, 2500, 700)] {
            let d = 8;
            let q = Tensor::randn(0f32, 1., (1, heads, l, d), &dev)?;
            let k = Tensor::randn(0f32, 1., (1, kv, offset + l, d), &dev)?;
            let v = Tensor::randn(0f32, 1., (1, kv, offset + l, d), &dev)?;
            let n_rep = heads / kv;
            assert_eq!(
                query_chunk(heads, offset + l, l) < l,
                l > 1000,
                "the case exercises {} chunking",
                if l > 1000 { "" } else { "no" }
            );
            let got = causal_attention(&q, &k, &v, n_rep)?;
            let want = eager(&q, &k, &v, n_rep)?;
            assert_eq!(got.dims(), want.dims());
            let err = rel_l2(&got, &want)?;
            assert!(
                err < 1e-6,
                "heads {heads} kv {kv} l {l} offset {offset}: {err}"
            );
            assert_eq!(got.dtype(), DType::F32);
        }
        Ok(())
    }

    #[test]
    fn the_score_tensor_stays_within_the_budget() {
        for (rows_per_query, keys, l) in [(16, 32_768, 32_768), (4, 65_536, 65_536), (1, 10, 3)] {
            let c = query_chunk(rows_per_query, keys, l);
            assert!(c >= 1 && c <= l);
            assert!(c == 1 || c * rows_per_query * keys <= SCORE_BUDGET);
        }
    }
}
