//! Attention of one new query per head against the cached keys (a decode step), fused on the CPU.
//!
//! The general path (`model::attention::attend`) makes four candle ops of it: the scores' matmul, a
//! softmax into a fresh buffer, a contiguous copy of the whole cached `V` (the cache is a strided
//! view of a larger buffer) and the second matmul. At eight sequences per step that was ~11 % of
//! the server's samples on the mid thinker for ~2 % of its arithmetic (benches/RESULTS.md). Here
//! each head reads its kv group's keys and values where the cache holds them, once.
//!
//! The op order is the general path's: scores `q·k` then scaled, softmax (`exp(s − max)`, summed,
//! normalised), then `Σ p·v`. On AVX-512 the heads of a kv group run together in a vector kernel
//! (`avx512` below) with the Cephes `expf` of the prompt attention; elsewhere a loop per head with
//! libm's. A step of several decode rows runs as one op over every sequence
//! ([`decode_attention_rows`]), each computed as it would be alone, so a token's result does not
//! depend on the batch.

use candle_core::{CpuStorage, DType, Layout, Result, Storage, Tensor};
use rayon::prelude::*;

/// Keys × heads from which the kv groups are split over threads (below, a layer's attention is a few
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
    let (_, heads, 1, d) = q.dims4().ok()? else {
        return None;
    };
    // One sequence of `decode_attention_rows`: `[1, 1, heads·d]` is `[1, heads, 1, d]` in memory.
    let out = decode_attention_rows(q, std::slice::from_ref(k), std::slice::from_ref(v), n_rep)?;
    Some(out.and_then(|out| out.reshape((1, heads, 1, d))))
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

    /// Whether rows `0..rows` of heads `0..heads` of sequence 0, `d` values each, lie in the data.
    fn holds(&self, heads: usize, rows: usize, d: usize) -> bool {
        if heads == 0 || rows == 0 {
            return false;
        }
        let last = self.start + (heads - 1) * self.head_stride + (rows - 1) * self.row_stride + d;
        last <= self.data.len()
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

/// One sequence of a decode step: its query (row `q_row` of `q`) and its `total` cached keys and
/// values.
struct Sequence<'a> {
    q: Operand<'a>,
    q_row: usize,
    k: Operand<'a>,
    v: Operand<'a>,
    total: usize,
}

impl Sequence<'_> {
    /// That the keys and values of `kv_heads` heads lie within their storage (the kernels index
    /// them unchecked).
    fn check(&self, kv_heads: usize, d: usize) -> Result<()> {
        for (operand, name) in [(&self.k, "k"), (&self.v, "v")] {
            if self.total > 0 && !operand.holds(kv_heads, self.total, d) {
                candle_core::bail!("decode attention: {name}'s layout runs past its storage")
            }
        }
        Ok(())
    }

    /// kv group `g`: its `n_rep` query heads, which read the group's keys and values together,
    /// into `out` (`n_rep·d` values). The same computation wherever it runs and whatever else is
    /// in the step, so a token's result does not depend on the batch.
    fn attend_group(&self, g: usize, n_rep: usize, d: usize, scale: f64, out: &mut [f32]) {
        let rows = Rows {
            k: &self.k,
            v: &self.v,
            head: g,
            total: self.total,
            d,
        };
        let queries = (0..n_rep).map(|r| self.q.row(g * n_rep + r, self.q_row, d));
        #[cfg(target_arch = "x86_64")]
        {
            if avx512::attend_group(queries.clone(), &rows, scale, out) {
                return;
            }
        }
        for (query, o) in queries.zip(out.chunks_mut(d)) {
            attend_head(query, &rows, scale, o);
        }
    }
}

/// The decode attention of several sequences in one parallel loop over every (sequence, kv group):
/// sequence i's query is row `i` of `q` `[1, heads, n, d]`, its cache views `keys[i]`, `values[i]`
/// `[1, kv_heads, total_i, d]`. Returns `[1, n, heads·d]`, sequence i's heads side by side in row i
/// (`o_proj`'s input), each row equal to what [`decode_attention`] gives that sequence alone.
/// `None` where the fused op does not apply to all of them.
pub fn decode_attention_rows(
    q: &Tensor,
    keys: &[Tensor],
    values: &[Tensor],
    n_rep: usize,
) -> Option<Result<Tensor>> {
    let (_, heads, n, d) = q.dims4().ok()?;
    let applies = q.device().is_cpu()
        && q.dtype() == DType::F32
        && q.dim(0).ok() == Some(1)
        && n == keys.len()
        && n == values.len()
        && n_rep > 0
        && keys.iter().zip(values).all(|(k, v)| {
            k.device().is_cpu()
                && k.dtype() == DType::F32
                && v.dtype() == DType::F32
                && k.dims() == v.dims()
                && matches!(k.dims4(), Ok((1, _, _, kd)) if kd == d)
        });
    if !applies {
        return None;
    }
    Some(attend_rows(q, keys, values, heads, n_rep, d))
}

fn attend_rows(
    q: &Tensor,
    keys: &[Tensor],
    values: &[Tensor],
    heads: usize,
    n_rep: usize,
    d: usize,
) -> Result<Tensor> {
    const OP: &str = "decode-attention";
    let kv_heads = heads / n_rep;
    if !heads.is_multiple_of(n_rep) || keys.iter().any(|k| k.dim(1).ok() != Some(kv_heads)) {
        let shapes: Vec<_> = keys.iter().map(|k| k.dims().to_vec()).collect();
        candle_core::bail!("{OP}: {heads} query heads, kv heads × {n_rep} of keys {shapes:?}")
    }
    let scale = 1.0 / (d as f64).sqrt();
    let (q_storage, q_layout) = q.storage_and_layout();
    let q_cpu = cpu_storage(&q_storage)?;
    let k_guards: Vec<_> = keys.iter().map(|k| k.storage_and_layout()).collect();
    let v_guards: Vec<_> = values.iter().map(|v| v.storage_and_layout()).collect();
    let mut sequences = Vec::with_capacity(keys.len());
    for (i, ((ks, kl), (vs, vl))) in k_guards.iter().zip(&v_guards).enumerate() {
        let sequence = Sequence {
            q: Operand::new(q_cpu, q_layout, OP, "q")?,
            q_row: i,
            k: Operand::new(cpu_storage(ks)?, kl, OP, "k")?,
            v: Operand::new(cpu_storage(vs)?, vl, OP, "v")?,
            total: kl.shape().dims()[2],
        };
        sequence.check(kv_heads, d)?;
        sequences.push(sequence);
    }
    let mut out = vec![0f32; sequences.len() * heads * d];
    let task = |t: usize, o: &mut [f32]| {
        sequences[t / kv_heads].attend_group(t % kv_heads, n_rep, d, scale, o)
    };
    let work: usize = sequences.iter().map(|s| s.total * heads).sum();
    if work >= PARALLEL_SCORES && out.len() > n_rep * d {
        out.par_chunks_mut(n_rep * d)
            .enumerate()
            .for_each(|(t, o)| task(t, o));
    } else {
        out.chunks_mut(n_rep * d)
            .enumerate()
            .for_each(|(t, o)| task(t, o));
    }
    Tensor::from_vec(out, (1, keys.len(), heads * d), q.device())
}

/// The CPU storage of a tensor (the callers checked the device).
fn cpu_storage(storage: &Storage) -> Result<&CpuStorage> {
    match storage {
        Storage::Cpu(s) => Ok(s),
        _ => candle_core::bail!("decode attention: not a CPU tensor"),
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

impl Rows<'_> {
    /// The group's first key row and the step between rows (checked by `Operand::holds`).
    #[cfg(target_arch = "x86_64")]
    fn k_rows(&self) -> (*const f32, usize) {
        let k = self.k;
        (
            k.data[k.start + self.head * k.head_stride..].as_ptr(),
            k.row_stride,
        )
    }

    /// The group's first value row and the step between rows.
    #[cfg(target_arch = "x86_64")]
    fn v_rows(&self) -> (*const f32, usize) {
        let v = self.v;
        (
            v.data[v.start + self.head * v.head_stride..].as_ptr(),
            v.row_stride,
        )
    }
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

/// The vector kernel of a kv group: head widths of 16, 32, 64 or 128 on AVX-512F.
///
/// Scores go 16 keys at a time: each key's products stay in a vector of 16 partial sums, and the
/// 16 vectors are folded into one vector of 16 scores by a transposing tree (15 folds of two
/// permutes and an add), in place of a horizontal sum per key. The softmax takes the Cephes `expf`
/// of `fast_softmax` (the prompt attention's, ≈1 ulp from libm) 16 lanes at a time, and `p·V` runs
/// in two independent chains of row updates. Keys and values go in chunks of [`CHUNK`] rows, each
/// used by all of the group's query heads while it is in cache.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::Rows;

    /// Keys per chunk: a chunk's keys (8 KB at d = 16, 64 KB at d = 128) are scored for every query
    /// head of the group while they sit in L1/L2, and its values likewise, instead of each head
    /// streaming the whole cache (at 3000 keys a group's K and V are 1.5 MB at d = 64).
    const CHUNK: usize = 128;

    /// Attends the group's query heads `queries` (`rows.d` values each) into `out` (the heads'
    /// outputs one after the other, zeroed); false, with `out` untouched, where the kernel does not
    /// apply.
    pub(super) fn attend_group<'a>(
        queries: impl Iterator<Item = &'a [f32]>,
        rows: &Rows,
        scale: f64,
        out: &mut [f32],
    ) -> bool {
        if !std::arch::is_x86_feature_detected!("avx512f") || rows.total == 0 {
            return false;
        }
        let queries: Vec<&[f32]> = queries.collect();
        let mut scores = vec![0f32; queries.len() * rows.total];
        let scale = scale as f32;
        // SAFETY: AVX-512F is present (checked above); `Rows` was checked to lie within its
        // storage (`Operand::holds`), each query holds `d` values and `out` `d` per query.
        unsafe {
            match rows.d {
                16 => group::<1>(&queries, rows, scale, &mut scores, out),
                32 => group::<2>(&queries, rows, scale, &mut scores, out),
                64 => group::<4>(&queries, rows, scale, &mut scores, out),
                128 => group::<8>(&queries, rows, scale, &mut scores, out),
                _ => return false,
            }
        }
        true
    }

    /// The group's heads of width `16·C`: scores chunk by chunk (every head per chunk), the
    /// softmax per head, then `p·V` chunk by chunk.
    #[target_feature(enable = "avx512f")]
    unsafe fn group<const C: usize>(
        queries: &[&[f32]],
        rows: &Rows,
        scale: f32,
        scores: &mut [f32],
        out: &mut [f32],
    ) {
        let total = rows.total;
        let d = 16 * C;
        let mut c0 = 0;
        while c0 < total {
            let c1 = (c0 + CHUNK).min(total);
            for (h, query) in queries.iter().enumerate() {
                score_keys::<C>(query, rows, scale, c0, c1, &mut scores[h * total..]);
            }
            c0 = c1;
        }
        for h in 0..queries.len() {
            softmax(&mut scores[h * total..(h + 1) * total]);
        }
        let mut c0 = 0;
        while c0 < total {
            let c1 = (c0 + CHUNK).min(total);
            for h in 0..queries.len() {
                add_values::<C>(
                    &scores[h * total..],
                    rows,
                    c0,
                    c1,
                    &mut out[h * d..(h + 1) * d],
                );
            }
            c0 = c1;
        }
    }

    /// `scores[j] = scale · q·k_j` for keys `c0..c1`, 16 keys per block (`c0` a multiple of 16).
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn score_keys<const C: usize>(
        query: &[f32],
        rows: &Rows,
        scale: f32,
        c0: usize,
        c1: usize,
        scores: &mut [f32],
    ) {
        let (k_rows, k_stride) = rows.k_rows();
        let q: [__m512; C] = std::array::from_fn(|c| _mm512_loadu_ps(query.as_ptr().add(16 * c)));
        let scale = _mm512_set1_ps(scale);
        let mut j0 = c0;
        while j0 < c1 {
            let keys = (c1 - j0).min(16);
            let mut sums = [_mm512_setzero_ps(); 16];
            if keys == 16 {
                for (i, sum) in sums.iter_mut().enumerate() {
                    *sum = dot::<C>(&q, k_rows.add((j0 + i) * k_stride));
                }
            } else {
                for (i, sum) in sums.iter_mut().enumerate().take(keys) {
                    *sum = dot::<C>(&q, k_rows.add((j0 + i) * k_stride));
                }
            }
            let s = _mm512_mul_ps(fold16(&sums), scale);
            _mm512_mask_storeu_ps(scores.as_mut_ptr().add(j0), lanes(keys), s);
            j0 += keys;
        }
    }

    /// `out += Σ_j p_j · v_j` over keys `c0..c1`, even and odd keys in separate chains.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn add_values<const C: usize>(
        p: &[f32],
        rows: &Rows,
        c0: usize,
        c1: usize,
        out: &mut [f32],
    ) {
        let (v_rows, v_stride) = rows.v_rows();
        let mut even: [__m512; C] =
            std::array::from_fn(|c| _mm512_loadu_ps(out.as_ptr().add(16 * c)));
        let mut odd = [_mm512_setzero_ps(); C];
        let mut j = c0;
        while j + 2 <= c1 {
            let (p0, p1) = (_mm512_set1_ps(p[j]), _mm512_set1_ps(p[j + 1]));
            let (r0, r1) = (v_rows.add(j * v_stride), v_rows.add((j + 1) * v_stride));
            for c in 0..C {
                even[c] = _mm512_fmadd_ps(p0, _mm512_loadu_ps(r0.add(16 * c)), even[c]);
                odd[c] = _mm512_fmadd_ps(p1, _mm512_loadu_ps(r1.add(16 * c)), odd[c]);
            }
            j += 2;
        }
        if j < c1 {
            let pj = _mm512_set1_ps(p[j]);
            let r = v_rows.add(j * v_stride);
            for (c, acc) in even.iter_mut().enumerate() {
                *acc = _mm512_fmadd_ps(pj, _mm512_loadu_ps(r.add(16 * c)), *acc);
            }
        }
        for c in 0..C {
            _mm512_storeu_ps(out.as_mut_ptr().add(16 * c), _mm512_add_ps(even[c], odd[c]));
        }
    }

    /// Lane-wise partial sums of `q · row` (16 lanes to be summed).
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn dot<const C: usize>(q: &[__m512; C], row: *const f32) -> __m512 {
        let mut acc = _mm512_mul_ps(q[0], _mm512_loadu_ps(row));
        for (c, qc) in q.iter().enumerate().skip(1) {
            acc = _mm512_fmadd_ps(*qc, _mm512_loadu_ps(row.add(16 * c)), acc);
        }
        acc
    }

    /// The first `n` (≤ 16) lanes.
    fn lanes(n: usize) -> __mmask16 {
        if n >= 16 {
            0xFFFF
        } else {
            ((1u32 << n) - 1) as __mmask16
        }
    }

    /// Permutation indices folding two vectors of groups of `width` lanes into one of groups of
    /// `width / 2`: `x`'s groups, halves added, in lanes 0..8, `y`'s in 8..16. `high` selects the
    /// second half of each group.
    const fn fold_indices(width: usize, high: bool) -> [i32; 16] {
        let half = width / 2;
        let mut idx = [0i32; 16];
        let mut lane = 0;
        while lane < 16 {
            let (side, m) = (lane / 8, lane % 8);
            let src = (m / half) * width + m % half + if high { half } else { 0 };
            idx[lane] = (src + 16 * side) as i32;
            lane += 1;
        }
        idx
    }

    const FOLDS: [[[i32; 16]; 2]; 4] = [
        [fold_indices(16, false), fold_indices(16, true)],
        [fold_indices(8, false), fold_indices(8, true)],
        [fold_indices(4, false), fold_indices(4, true)],
        [fold_indices(2, false), fold_indices(2, true)],
    ];

    /// Lane i of the result: the sum of the 16 lanes of `v[i]`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn fold16(v: &[__m512; 16]) -> __m512 {
        let mut cur = *v;
        let mut n = 16;
        for [low, high] in &FOLDS {
            let low = _mm512_loadu_si512(low.as_ptr().cast());
            let high = _mm512_loadu_si512(high.as_ptr().cast());
            for i in 0..n / 2 {
                let (x, y) = (cur[2 * i], cur[2 * i + 1]);
                cur[i] = _mm512_add_ps(
                    _mm512_permutex2var_ps(x, low, y),
                    _mm512_permutex2var_ps(x, high, y),
                );
            }
            n /= 2;
        }
        cur[0]
    }

    /// candle's softmax order (`exp(s − max)`, summed, normalised) with the Cephes `expf`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn softmax(row: &mut [f32]) {
        let n = row.len();
        let mut max = _mm512_set1_ps(f32::NEG_INFINITY);
        let mut j = 0;
        while j < n {
            let m = lanes(n - j);
            max = _mm512_mask_max_ps(max, m, max, _mm512_maskz_loadu_ps(m, row.as_ptr().add(j)));
            j += 16;
        }
        let max = _mm512_set1_ps(_mm512_reduce_max_ps(max));
        let mut sum = _mm512_setzero_ps();
        let mut j = 0;
        while j < n {
            let m = lanes(n - j);
            let e = exp(_mm512_sub_ps(
                _mm512_maskz_loadu_ps(m, row.as_ptr().add(j)),
                max,
            ));
            sum = _mm512_mask_add_ps(sum, m, sum, e);
            _mm512_mask_storeu_ps(row.as_mut_ptr().add(j), m, e);
            j += 16;
        }
        let inv = _mm512_set1_ps(1.0 / _mm512_reduce_add_ps(sum));
        let mut j = 0;
        while j < n {
            let m = lanes(n - j);
            let x = _mm512_maskz_loadu_ps(m, row.as_ptr().add(j));
            _mm512_mask_storeu_ps(row.as_mut_ptr().add(j), m, _mm512_mul_ps(x, inv));
            j += 16;
        }
    }

    /// `fast_softmax::exp` on 16 lanes, operation for operation (so the same values).
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn exp(x: __m512) -> __m512 {
        const SHIFTER: f32 = 12_582_912.0;
        let c = _mm512_set1_ps;
        let (add, mul, sub) = (_mm512_add_ps, _mm512_mul_ps, _mm512_sub_ps);
        let x = _mm512_min_ps(_mm512_max_ps(x, c(-87.0)), c(88.0));
        let t = add(mul(x, c(std::f32::consts::LOG2_E)), c(SHIFTER));
        let n = sub(t, c(SHIFTER));
        let r = add(sub(x, mul(n, c(0.693_359_4))), mul(n, c(2.121_944_4e-4)));
        let mut p = add(mul(c(1.987_569_1e-4), r), c(1.398_199_9e-3));
        p = add(mul(p, r), c(8.333_452e-3));
        p = add(mul(p, r), c(4.166_579_6e-2));
        p = add(mul(p, r), c(1.666_666_5e-1));
        p = add(mul(p, r), c(0.5));
        let y = add(add(mul(mul(p, r), r), r), c(1.0));
        let bits = _mm512_sub_epi32(_mm512_castps_si512(t), _mm512_set1_epi32(0x4B40_0000));
        let scale = _mm512_slli_epi32::<23>(_mm512_add_epi32(bits, _mm512_set1_epi32(127)));
        mul(y, _mm512_castsi512_ps(scale))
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
        // d of 16/32/64/128 take the vector kernel (key blocks of 16 with and without a tail),
        // d = 8 the plain loop; one kv group runs its heads on one thread.
        for (heads, kv, total, d) in [
            (4, 2, 7, 8),
            (16, 4, 300, 64),
            (8, 8, 2100, 16),
            (16, 2, 33, 128),
            (4, 1, 1, 32),
            (2, 2, 16, 64),
        ] {
            let q = Tensor::randn(0f32, 1., (1, heads, 1, d), &dev)?;
            // The cache's layout: a larger buffer, narrowed along the sequence.
            let k_buf = Tensor::randn(0f32, 1., (1, kv, total + 5, d), &dev)?;
            let v_buf = Tensor::randn(0f32, 1., (1, kv, total + 5, d), &dev)?;
            let (k, v) = (k_buf.narrow(2, 0, total)?, v_buf.narrow(2, 0, total)?);
            assert!(kv == 1 || !k.is_contiguous());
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
    fn several_sequences_at_once_equal_each_alone() -> Result<()> {
        let dev = Device::Cpu;
        // (heads, kv heads, d): the vector kernel and the plain loop; caches of different lengths.
        for (heads, kv, d) in [(16, 4, 64), (4, 2, 8), (8, 1, 32)] {
            let totals = [1, 40, 300, 17];
            let q = Tensor::randn(0f32, 1., (1, heads, totals.len(), d), &dev)?;
            let mut keys = Vec::new();
            let mut values = Vec::new();
            for &total in &totals {
                let k = Tensor::randn(0f32, 1., (1, kv, total + 3, d), &dev)?;
                let v = Tensor::randn(0f32, 1., (1, kv, total + 3, d), &dev)?;
                keys.push(k.narrow(2, 0, total)?);
                values.push(v.narrow(2, 0, total)?);
            }
            let n_rep = heads / kv;
            let together = decode_attention_rows(&q, &keys, &values, n_rep).expect("applies")?;
            assert_eq!(together.dims(), &[1, totals.len(), heads * d]);
            for i in 0..totals.len() {
                let qi = q.narrow(2, i, 1)?.contiguous()?;
                let alone = decode_attention(&qi, &keys[i], &values[i], n_rep).expect("applies")?;
                assert_eq!(
                    together.get(0)?.get(i)?.to_vec1::<f32>()?,
                    alone.flatten_all()?.to_vec1::<f32>()?,
                    "heads {heads} kv {kv} d {d}, sequence {i}"
                );
            }
        }
        Ok(())
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_vector_exp_is_the_scalar_one() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            return;
        }
        use std::arch::x86_64::*;
        let xs: Vec<f32> = (0..4096).map(|i| -100.0 + i as f32 * 0.0471).collect();
        for chunk in xs.chunks_exact(16) {
            let mut got = [0f32; 16];
            // SAFETY: AVX-512F is present (checked above); both buffers hold 16 values.
            unsafe {
                let e = avx512::exp(_mm512_loadu_ps(chunk.as_ptr()));
                _mm512_storeu_ps(got.as_mut_ptr(), e);
            }
            for (x, g) in chunk.iter().zip(got) {
                assert_eq!(
                    g.to_bits(),
                    crate::model::fast_softmax::exp(*x).to_bits(),
                    "exp({x})"
                );
            }
        }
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
