//! `--quant q8_0` on the CPU: 8-bit weights in blocks of 32 with one f32 scale each (GGML's q8_0
//! with an f32 scale), and dot products against activations quantized the same way. candle's q8_0
//! kernel is AVX2 (32 weights per multiply); this one uses AVX-512BW where the CPU has it (64 per
//! multiply; VNNI not used), with a portable fallback.

#[cfg(target_arch = "x86_64")]
use super::row_tiles::{for_row_count, task_outputs};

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
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F (checked above); the body is safe code.
                return unsafe { push_blocks_avx512(self, values) };
            }
        }
        push_blocks(self, values)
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

/// [`push_blocks`] compiled for AVX-512: the build targets baseline x86-64, where `round` is a
/// call to libm per value (a batched decode step quantizes ~70 k activations per layer).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn push_blocks_avx512(rows: &mut Q8Rows, values: &[f32]) {
    push_blocks(rows, values)
}

#[inline(always)]
fn push_blocks(rows: &mut Q8Rows, values: &[f32]) {
    let start = rows.qs.len();
    rows.qs.resize(start + values.len(), 0);
    rows.scales.reserve(values.len() / BLOCK);
    for (block, qs) in values
        .chunks_exact(BLOCK)
        .zip(rows.qs[start..].chunks_exact_mut(BLOCK))
    {
        let max = block.iter().fold(0f32, |m, v| m.max(v.abs()));
        let scale = max / 127.0;
        let inverse = if scale > 0.0 { 1.0 / scale } else { 0.0 };
        rows.scales.push(scale);
        for (q, v) in qs.iter_mut().zip(block) {
            *q = (v * inverse).round().clamp(-127.0, 127.0) as i8;
        }
    }
}

/// Input rows one call of a [`RowsDot`] multiplies by a weight row at most.
pub const ROWS: usize = 8;

/// For the weight rows `first..first + n` and every row `r` of `x` (at most [`ROWS`]; same width):
/// `out[o·stride + r] = Σ w_(first+o)·x_r`, `n = out.len().div_ceil(stride)`. Each weight row is
/// read once for all the input rows.
pub type RowsDot = fn(&Q8Rows, usize, &Q8Rows, &mut [f32], usize);

/// The fastest [`RowsDot`] this CPU runs. Every kernel sums a product the same way whatever the
/// number of rows, so a row's results do not depend on what shares the call.
pub fn rows_dot() -> RowsDot {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
        {
            return rows_dot_avx512;
        }
    }
    rows_dot_portable
}

fn rows_dot_portable(w: &Q8Rows, first: usize, x: &Q8Rows, out: &mut [f32], stride: usize) {
    for (o, outs) in out.chunks_mut(stride).enumerate() {
        let (wq, ws) = w.row(first + o);
        for (r, slot) in outs.iter_mut().take(x.rows()).enumerate() {
            let (xq, xs) = x.row(r);
            *slot = dot_blocks_portable(wq, ws, xq, xs);
        }
    }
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
fn rows_dot_avx512(w: &Q8Rows, first: usize, x: &Q8Rows, out: &mut [f32], stride: usize) {
    assert_eq!(w.k, x.k);
    let rows = x.rows();
    let outputs = task_outputs(rows, ROWS, first, w.rows(), out.len(), stride);
    if rows == 0 {
        return;
    }
    // SAFETY: chosen by `rows_dot` only when the CPU has AVX-512F and AVX-512BW; the rows and the
    // output slots exist (`task_outputs`) and the rows hold whole blocks of the same width, all the
    // kernel reads.
    for_row_count!(rows, R => unsafe {
        dot_rows_avx512::<R>(w, first..first + outputs, x, out, stride)
    })
}

/// Two blocks (64 values) per step: `|w|` (unsigned) times `x` with `w`'s sign (`maddubs`), pairs
/// summed to 32 bits (`madd`), scaled per block and accumulated in f32 — the weight's 64 values
/// loaded, made absolute and their signs taken once for the `R` input rows.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn dot_rows_avx512<const R: usize>(
    w: &Q8Rows,
    outputs: std::ops::Range<usize>,
    x: &Q8Rows,
    out: &mut [f32],
    stride: usize,
) {
    let xs_rows: [(&[i8], &[f32]); R] = std::array::from_fn(|r| x.row(r));
    for (o, j) in outputs.enumerate() {
        let (wq, ws) = w.row(j);
        dot_row_avx512::<R>(wq, ws, &xs_rows, &mut out[o * stride..o * stride + R]);
    }
}

/// One weight row of [`dot_rows_avx512`].
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn dot_row_avx512<const R: usize>(
    wq: &[i8],
    ws: &[f32],
    xs_rows: &[(&[i8], &[f32]); R],
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    let blocks = ws.len();
    let pairs = blocks / 2;
    let ones = _mm512_set1_epi16(1);
    let zero = _mm512_setzero_si512();
    let mut acc = [_mm512_setzero_ps(); R];
    for p in 0..pairs {
        // Past the row's end too (the next rows follow): a prefetch never faults.
        _mm_prefetch::<_MM_HINT_T0>(wq.as_ptr().wrapping_add(p * 2 * BLOCK + PREFETCH_BYTES));
        _mm_prefetch::<_MM_HINT_T0>(
            ws.as_ptr()
                .wrapping_add(2 * p + PREFETCH_BYTES / BLOCK)
                .cast(),
        );
        let wv = _mm512_loadu_si512(wq.as_ptr().add(p * 2 * BLOCK).cast());
        let negative = _mm512_movepi8_mask(wv);
        let magnitude = _mm512_abs_epi8(wv);
        // Lanes 0–7 hold the first block's sums, 8–15 the second's.
        let w_scale = _mm512_mask_blend_ps(
            0xFF00,
            _mm512_set1_ps(ws[2 * p]),
            _mm512_set1_ps(ws[2 * p + 1]),
        );
        for (a, (xq, xs)) in acc.iter_mut().zip(xs_rows) {
            let xv = _mm512_loadu_si512(xq.as_ptr().add(p * 2 * BLOCK).cast());
            let x_signed = _mm512_mask_sub_epi8(xv, negative, zero, xv);
            let pairs16 = _mm512_maddubs_epi16(magnitude, x_signed);
            let sums = _mm512_cvtepi32_ps(_mm512_madd_epi16(pairs16, ones));
            let x_scale = _mm512_mask_blend_ps(
                0xFF00,
                _mm512_set1_ps(xs[2 * p]),
                _mm512_set1_ps(xs[2 * p + 1]),
            );
            *a = _mm512_fmadd_ps(sums, _mm512_mul_ps(w_scale, x_scale), *a);
        }
    }
    for (o, (a, (xq, xs))) in out.iter_mut().zip(acc.iter().zip(xs_rows)) {
        let mut total = _mm512_reduce_add_ps(*a);
        if blocks % 2 == 1 {
            let b = blocks - 1;
            total += dot_blocks_portable(&wq[b * BLOCK..], &ws[b..], &xq[b * BLOCK..], &xs[b..]);
        }
        *o = total;
    }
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
                let (mut want, mut got) = ([0f32; 2], [0f32; 2]);
                rows_dot_portable(&w, j, &x, &mut want, 2);
                rows_dot()(&w, j, &x, &mut got, 2);
                for r in 0..2 {
                    assert!(
                        (got[r] - want[r]).abs() <= 1e-4 * want[r].abs().max(1.0),
                        "k {k} row {j}·{r}: {} vs {}",
                        got[r],
                        want[r]
                    );
                }
            }
        }
    }

    #[test]
    fn a_rows_result_does_not_depend_on_the_rows_beside_it() {
        let k = 1056; // an odd number of blocks
        let inputs = values(ROWS * k, 5);
        let w = Q8Rows::quantize(&values(3 * k, 4), k);
        let x = Q8Rows::quantize(&inputs, k);
        // Weight rows 1 and 2 against all the rows, output-major with a stride of ROWS.
        let mut all = [0f32; 2 * ROWS];
        rows_dot()(&w, 1, &x, &mut all, ROWS);
        for rows in 1..=ROWS {
            let some_x = Q8Rows::quantize(&inputs[..rows * k], k);
            let mut some = vec![0f32; 2 * rows];
            rows_dot()(&w, 1, &some_x, &mut some, rows);
            assert_eq!(some[..rows], all[..rows], "{rows} rows, output 1");
            assert_eq!(
                some[rows..],
                all[ROWS..ROWS + rows],
                "{rows} rows, output 2"
            );
        }
        let mut portable = [0f32; 2 * ROWS];
        rows_dot_portable(&w, 1, &x, &mut portable, ROWS);
        for (got, want) in all.iter().zip(&portable) {
            assert!((got - want).abs() <= 1e-4 * want.abs().max(1.0));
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
