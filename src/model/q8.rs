//! `--quant q8_0` on the CPU: 8-bit weights in blocks of 32 with one f32 scale each (GGML's q8_0
//! with an f32 scale), and dot products against activations quantized the same way. candle's q8_0
//! kernel is AVX2 (32 weights per multiply); this one uses AVX-512BW where the CPU has it (64 per
//! multiply; VNNI not used), with a portable fallback.

/// Values per block.
pub const BLOCK: usize = 32;
/// How far ahead of the block pair being multiplied its weights (and their scales, as far ahead in
/// blocks) are prefetched into L1: the L2 streamer alone left the kernel waiting on weight loads
/// (as in `model::q4k`; benches/RESULTS.md).
const PREFETCH_BYTES: usize = 2048;

/// Rows of values in 8-bit blocks: a weight `[n, k]` or a batch of activation rows.
#[derive(Debug, Clone, Default)]
pub struct Q8Rows {
    /// Row-major, `rows · k` values in `[-127, 127]` (never -128: the kernels negate them).
    qs: Vec<i8>,
    /// One per block: the value of a quantum.
    scales: Vec<f32>,
    k: usize,
}

impl Q8Rows {
    /// Empty rows of width `k` (a multiple of [`BLOCK`]).
    pub fn with_width(k: usize) -> Self {
        debug_assert_eq!(k % BLOCK, 0);
        Self {
            k,
            ..Self::default()
        }
    }

    /// Appends whole rows (`values.len()` a multiple of `k`).
    pub fn push_rows(&mut self, values: &[f32]) {
        self.qs.reserve(values.len());
        self.scales.reserve(values.len() / BLOCK);
        for block in values.chunks_exact(BLOCK) {
            let max = block.iter().fold(0f32, |m, v| m.max(v.abs()));
            let scale = max / 127.0;
            let inverse = if scale > 0.0 { 1.0 / scale } else { 0.0 };
            self.scales.push(scale);
            self.qs.extend(
                block
                    .iter()
                    .map(|v| (v * inverse).round().clamp(-127.0, 127.0) as i8),
            );
        }
    }

    /// `values` `[rows, k]` quantized.
    pub fn quantize(values: &[f32], k: usize) -> Self {
        let mut rows = Self::with_width(k);
        rows.push_rows(values);
        rows
    }

    pub fn rows(&self) -> usize {
        self.qs.len() / self.k.max(1)
    }

    /// The values back in floats.
    pub fn to_float(&self) -> Vec<f32> {
        let mut out = vec![0f32; self.qs.len()];
        for ((o, q), &s) in out
            .chunks_exact_mut(BLOCK)
            .zip(self.qs.chunks_exact(BLOCK))
            .zip(&self.scales)
        {
            for (x, &v) in o.iter_mut().zip(q) {
                *x = v as f32 * s;
            }
        }
        out
    }

    fn row(&self, r: usize) -> (&[i8], &[f32]) {
        let blocks = self.k / BLOCK;
        (
            &self.qs[r * self.k..(r + 1) * self.k],
            &self.scales[r * blocks..(r + 1) * blocks],
        )
    }
}

/// `Σ w·x` of row `j` of `w` and row `r` of `x` (same width).
pub type RowDot = fn(&Q8Rows, usize, &Q8Rows, usize) -> f32;

/// The fastest row dot product this CPU runs.
pub fn row_dot() -> RowDot {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
        {
            return row_dot_avx512;
        }
    }
    row_dot_portable
}

fn row_dot_portable(w: &Q8Rows, j: usize, x: &Q8Rows, r: usize) -> f32 {
    let ((wq, ws), (xq, xs)) = (w.row(j), x.row(r));
    dot_blocks_portable(wq, ws, xq, xs)
}

fn dot_blocks_portable(wq: &[i8], ws: &[f32], xq: &[i8], xs: &[f32]) -> f32 {
    wq.chunks_exact(BLOCK)
        .zip(xq.chunks_exact(BLOCK))
        .zip(ws.iter().zip(xs))
        .map(|((a, b), (sa, sb))| {
            let sum: i32 = a.iter().zip(b).map(|(&p, &q)| p as i32 * q as i32).sum();
            sum as f32 * sa * sb
        })
        .sum()
}

#[cfg(target_arch = "x86_64")]
fn row_dot_avx512(w: &Q8Rows, j: usize, x: &Q8Rows, r: usize) -> f32 {
    let ((wq, ws), (xq, xs)) = (w.row(j), x.row(r));
    // SAFETY: chosen by `row_dot` only when the CPU has AVX-512F and AVX-512BW; the slices are
    // whole blocks of equal length (`row`), which is all the kernel reads.
    unsafe { dot_blocks_avx512(wq, ws, xq, xs) }
}

/// Two blocks (64 values) per step: `|w|` (unsigned) times `x` with `w`'s sign (`maddubs`), pairs
/// summed to 32 bits (`madd`), scaled per block and accumulated in f32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn dot_blocks_avx512(wq: &[i8], ws: &[f32], xq: &[i8], xs: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let blocks = ws.len();
    let pairs = blocks / 2;
    let ones = _mm512_set1_epi16(1);
    let zero = _mm512_setzero_si512();
    let mut acc = _mm512_setzero_ps();
    for p in 0..pairs {
        // Past the row's end too (the next rows follow): a prefetch never faults.
        _mm_prefetch::<_MM_HINT_T0>(wq.as_ptr().wrapping_add(p * 2 * BLOCK + PREFETCH_BYTES));
        _mm_prefetch::<_MM_HINT_T0>(
            ws.as_ptr()
                .wrapping_add(2 * p + PREFETCH_BYTES / BLOCK)
                .cast(),
        );
        let w = _mm512_loadu_si512(wq.as_ptr().add(p * 2 * BLOCK).cast());
        let x = _mm512_loadu_si512(xq.as_ptr().add(p * 2 * BLOCK).cast());
        let negative = _mm512_movepi8_mask(w);
        let x_signed = _mm512_mask_sub_epi8(x, negative, zero, x);
        let pairs16 = _mm512_maddubs_epi16(_mm512_abs_epi8(w), x_signed);
        let sums = _mm512_cvtepi32_ps(_mm512_madd_epi16(pairs16, ones));
        // Lanes 0–7 hold the first block's sums, 8–15 the second's.
        let scale = _mm512_mask_blend_ps(
            0xFF00,
            _mm512_set1_ps(ws[2 * p] * xs[2 * p]),
            _mm512_set1_ps(ws[2 * p + 1] * xs[2 * p + 1]),
        );
        acc = _mm512_fmadd_ps(sums, scale, acc);
    }
    let mut total = _mm512_reduce_add_ps(acc);
    if blocks % 2 == 1 {
        let b = blocks - 1;
        total += dot_blocks_portable(&wq[b * BLOCK..], &ws[b..], &xq[b * BLOCK..], &xs[b..]);
    }
    total
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Deterministic values in [-1, 1) (a linear congruential generator), shared by the kernel tests.
    pub(crate) fn values(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (s >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn every_kernel_gives_the_exact_integer_dot_product() {
        // Odd and even block counts; an all-zero row (scale 0).
        for k in [32, 64, 96, 1024, 2080] {
            let mut w_values = values(3 * k, 1);
            w_values[..k].iter_mut().for_each(|v| *v = 0.0);
            let w = Q8Rows::quantize(&w_values, k);
            let x = Q8Rows::quantize(&values(2 * k, 2), k);
            for j in 0..3 {
                for r in 0..2 {
                    let want = row_dot_portable(&w, j, &x, r);
                    let got = row_dot()(&w, j, &x, r);
                    assert!(
                        (got - want).abs() <= 1e-4 * want.abs().max(1.0),
                        "k {k} row {j}·{r}: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn quantization_is_within_half_a_quantum_and_never_minus_128() {
        let v = values(4096, 3);
        let q = Q8Rows::quantize(&v, 128);
        assert_eq!(q.rows(), 32);
        assert!(q.qs.iter().all(|&x| x != i8::MIN));
        for ((a, b), s) in v
            .chunks(BLOCK)
            .zip(q.to_float().chunks(BLOCK))
            .zip(&q.scales)
        {
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() <= 0.5 * s + 1e-7);
            }
        }
    }
}
