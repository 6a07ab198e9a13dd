//! `--quant q4k` on the CPU: GGML's Q4_K numbers — super-blocks of 256 values, eight sub-blocks of
//! 32 with 6-bit scales and mins, f16 super-scales, quantized by candle (the reference quantizer) —
//! repacked for our dot products against activations in 8 bits (GGML's q8_K numbers).
//!
//! Why repack: candle's q4k × q8k kernel is AVX2 (32 values per multiply) and decodes the packed
//! 6-bit scales in every block of every dot product. Here the scales are unpacked once at load
//! and the activations are stored in the order the 4-bit nibbles come out of a 64-byte load, so
//! an AVX-512BW step multiplies 64 values with no shuffles (VNNI not used); portable fallback.

#[cfg(target_arch = "x86_64")]
use super::row_tiles::{for_row_count, task_outputs};

use candle_core::quantized::k_quants::{BlockQ4K, GgmlType};

/// How far ahead of the super-block being multiplied its weights are prefetched into L1. Without
/// it the kernel waited on the weight loads: the L2 streamer does not cross 4 KB pages, and the
/// 8-bit activations leave the integer units idle between misses (mid LM head, 1 row: 5.8 → 3.4
/// ms, 92 MB at 27 GB/s; 512 B: 5.3, 1 KB: 4.1, 4 KB: 3.3; benches/RESULTS.md).
const PREFETCH_BYTES: usize = 2048;

/// Values per super-block.
pub const SUPER: usize = 256;
const SUBS: usize = 8;
const SUB: usize = 32;

/// GGML's `block_q4_K`: `d`, `dmin` (f16), the packed 6-bit scales and mins (12 bytes), then 128
/// bytes of nibbles. candle's `BlockQ4K` is `#[repr(C)]` with exactly these fields and asserts the
/// size; its fields are private to candle, so the bytes are read through this layout.
const GGML_Q4K_BYTES: usize = 144;
const _: () = assert!(std::mem::size_of::<BlockQ4K>() == GGML_Q4K_BYTES);

/// One super-block of weights: value `i` of sub-block `s` is `d·scales[s]·q − dmin·mins[s]`.
#[derive(Debug, Clone, Copy)]
struct WeightBlock {
    d: f32,
    dmin: f32,
    scales: [u8; SUBS],
    mins: [u8; SUBS],
    /// GGML's order: byte `32j + i` holds value `64j + i` (low nibble) and `64j + 32 + i` (high).
    qs: [u8; SUPER / 2],
}

/// One super-block of activations in 8 bits (`value ≈ d·q`), sub-blocks in the order the weight
/// nibbles come out of a 64-byte load: 0, 2, 1, 3, 4, 6, 5, 7.
#[derive(Debug, Clone, Copy)]
struct ActivationBlock {
    d: f32,
    qs: [i8; SUPER],
    /// Per sub-block (natural order): the sum of its `qs`, for the mins.
    sums: [i16; SUBS],
}

/// Where sub-block `s` of the natural order sits in an [`ActivationBlock`].
const PLACE: [usize; SUBS] = [0, 2, 1, 3, 4, 6, 5, 7];

/// Rows of a `[n, k]` weight in Q4_K.
#[derive(Debug, Clone, Default)]
pub struct Q4KRows {
    blocks: Vec<WeightBlock>,
    k: usize,
}

impl Q4KRows {
    /// Empty rows of width `k` (a multiple of [`SUPER`]).
    pub fn with_width(k: usize) -> Self {
        debug_assert_eq!(k % SUPER, 0);
        Self {
            k,
            ..Self::default()
        }
    }

    /// Appends whole rows (`values.len()` a multiple of `k`), quantized by candle's Q4_K.
    pub fn push_rows(&mut self, values: &[f32]) {
        let mut ggml = vec![BlockQ4K::zeros(); values.len() / SUPER];
        BlockQ4K::from_float(values, &mut ggml);
        self.blocks.extend(ggml.iter().map(unpack));
    }

    pub fn rows(&self) -> usize {
        self.blocks.len() * SUPER / self.k.max(1)
    }

    /// The values back in floats (what candle's Q4_K `to_float` gives).
    pub fn to_float(&self) -> Vec<f32> {
        let mut out = vec![0f32; self.blocks.len() * SUPER];
        for (o, b) in out.chunks_exact_mut(SUPER).zip(&self.blocks) {
            for (v, x) in o.iter_mut().enumerate() {
                let s = v / SUB;
                *x = b.d * b.scales[s] as f32 * nibble(b, v) as f32 - b.dmin * b.mins[s] as f32;
            }
        }
        out
    }

    fn row(&self, r: usize) -> &[WeightBlock] {
        let per_row = self.k / SUPER;
        &self.blocks[r * per_row..(r + 1) * per_row]
    }
}

/// Activation rows in 8 bits, one [`ActivationBlock`] per 256 values.
#[derive(Debug, Clone)]
pub struct Q8KRows {
    blocks: Vec<ActivationBlock>,
    k: usize,
}

impl Q8KRows {
    /// `values` `[rows, k]` quantized as candle's `quantize_row_q8k` does: per super-block, the
    /// value of largest magnitude maps to −127, the rest round to nearest.
    pub fn quantize(values: &[f32], k: usize) -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F (checked above); the body is safe code.
                return Self {
                    blocks: unsafe { quantize_blocks_avx512(values) },
                    k,
                };
            }
        }
        Self {
            blocks: quantize_blocks(values),
            k,
        }
    }

    pub fn rows(&self) -> usize {
        self.blocks.len() * SUPER / self.k.max(1)
    }

    fn row(&self, r: usize) -> &[ActivationBlock] {
        let per_row = self.k / SUPER;
        &self.blocks[r * per_row..(r + 1) * per_row]
    }
}

/// [`quantize_blocks`] compiled for AVX-512: the build targets baseline x86-64, where `round` is
/// a call to libm per value (a batched decode step quantizes ~70 k activations per layer).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn quantize_blocks_avx512(values: &[f32]) -> Vec<ActivationBlock> {
    quantize_blocks(values)
}

#[inline(always)]
fn quantize_blocks(values: &[f32]) -> Vec<ActivationBlock> {
    // Plain loops, not `map(..).collect()`: the iterator's `fold` is a function of its own that
    // was not inlined into `quantize_blocks_avx512`, so it ran for the baseline target and called
    // libm's `roundf` per value after all (5.4 µs for 1024 values; benches/RESULTS.md).
    let mut blocks = Vec::with_capacity(values.len() / SUPER);
    for x in values.chunks_exact(SUPER) {
        let (mut amax, mut max) = (0f32, 0f32);
        for &v in x {
            if v.abs() > amax {
                amax = v.abs();
                max = v;
            }
        }
        let mut b = ActivationBlock {
            d: 0.0,
            qs: [0; SUPER],
            sums: [0; SUBS],
        };
        if amax == 0.0 {
            blocks.push(b);
            continue;
        }
        let iscale = -127.0 / max;
        for (s, sub) in x.chunks_exact(SUB).enumerate() {
            let at = PLACE[s] * SUB;
            let mut sum = 0i16;
            for (i, &v) in sub.iter().enumerate() {
                let q = (iscale * v).round().clamp(-128.0, 127.0) as i8;
                b.qs[at + i] = q;
                sum += q as i16;
            }
            b.sums[s] = sum;
        }
        b.d = 1.0 / iscale;
        blocks.push(b);
    }
    blocks
}

fn nibble(b: &WeightBlock, v: usize) -> u8 {
    let (j, i) = (v / 64, v % 64);
    let byte = b.qs[32 * j + i % 32];
    if i < 32 {
        byte & 0x0F
    } else {
        byte >> 4
    }
}

/// GGML's block bytes into a [`WeightBlock`] (`get_scale_min_k4` for the 6-bit fields).
fn unpack(block: &BlockQ4K) -> WeightBlock {
    // SAFETY: `BlockQ4K` is `#[repr(C)]` of two f16, `[u8; 12]` and `[u8; 128]`: 144 bytes
    // (asserted above), no padding, every byte initialised; read as bytes only.
    let bytes: &[u8; GGML_Q4K_BYTES] =
        unsafe { &*(block as *const BlockQ4K).cast::<[u8; GGML_Q4K_BYTES]>() };
    let f16_at = |i: usize| half::f16::from_ne_bytes([bytes[i], bytes[i + 1]]).to_f32();
    let packed = &bytes[4..16];
    let mut scales = [0u8; SUBS];
    let mut mins = [0u8; SUBS];
    for j in 0..SUBS {
        let (sc, m) = if j < 4 {
            (packed[j] & 63, packed[j + 4] & 63)
        } else {
            (
                (packed[j + 4] & 0xF) | ((packed[j - 4] >> 6) << 4),
                (packed[j + 4] >> 4) | ((packed[j] >> 6) << 4),
            )
        };
        scales[j] = sc;
        mins[j] = m;
    }
    let mut qs = [0u8; SUPER / 2];
    qs.copy_from_slice(&bytes[16..]);
    WeightBlock {
        d: f16_at(0),
        dmin: f16_at(2),
        scales,
        mins,
        qs,
    }
}

/// Input rows one call of a [`RowsDot`] multiplies by a weight row at most.
pub const ROWS: usize = 8;

/// For the weight rows `first..first + n` and every row `r` of `x` (at most [`ROWS`]; same width):
/// `out[o·stride + r] = Σ w_(first+o)·x_r`, `n = out.len().div_ceil(stride)`. Each weight row is
/// read and unpacked once for all the input rows.
pub type RowsDot = fn(&Q4KRows, usize, &Q8KRows, &mut [f32], usize);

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

fn rows_dot_portable(w: &Q4KRows, first: usize, x: &Q8KRows, out: &mut [f32], stride: usize) {
    for (o, outs) in out.chunks_mut(stride).enumerate() {
        for (r, slot) in outs.iter_mut().take(x.rows()).enumerate() {
            *slot = w
                .row(first + o)
                .iter()
                .zip(x.row(r))
                .map(|(wb, xb)| {
                    let (mut scaled, mut mins) = (0i32, 0i32);
                    for (s, place) in PLACE.iter().enumerate() {
                        let at = place * SUB;
                        let dot: i32 = (0..SUB)
                            .map(|i| nibble(wb, s * SUB + i) as i32 * xb.qs[at + i] as i32)
                            .sum();
                        scaled += wb.scales[s] as i32 * dot;
                        mins += wb.mins[s] as i32 * xb.sums[s] as i32;
                    }
                    xb.d * (wb.d * scaled as f32 - wb.dmin * mins as f32)
                })
                .sum();
        }
    }
}

#[cfg(target_arch = "x86_64")]
fn rows_dot_avx512(w: &Q4KRows, first: usize, x: &Q8KRows, out: &mut [f32], stride: usize) {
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

/// Per super-block, two steps of 128 values: one 64-byte load of nibbles gives sub-blocks
/// (4p, 4p+2) in its low nibbles and (4p+1, 4p+3) in its high ones, multiplied (`maddubs`: the
/// nibbles are unsigned) by the activations stored in that order, each 16-bit pair sum then
/// weighted by its sub-block's scale (`madd`) into 32 bits; the mins come from the activation sums.
/// The nibbles and the scales are unpacked once for the `R` input rows.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn dot_rows_avx512<const R: usize>(
    w: &Q4KRows,
    outputs: std::ops::Range<usize>,
    x: &Q8KRows,
    out: &mut [f32],
    stride: usize,
) {
    let x_rows: [&[ActivationBlock]; R] = std::array::from_fn(|r| x.row(r));
    for (o, j) in outputs.enumerate() {
        dot_row_avx512::<R>(w.row(j), &x_rows, &mut out[o * stride..o * stride + R]);
    }
}

/// One weight row of [`dot_rows_avx512`].
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn dot_row_avx512<const R: usize>(
    w: &[WeightBlock],
    x_rows: &[&[ActivationBlock]; R],
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    let low_nibbles = _mm512_set1_epi8(0x0F);
    // Lane picks of the eight 16-bit scales: [s]×16 in the low 256 bits, [s+2]×16 in the high.
    let pick = |a: i16, b: i16| {
        _mm512_inserti64x4::<1>(
            _mm512_castsi256_si512(_mm256_set1_epi16(a)),
            _mm256_set1_epi16(b),
        )
    };
    let picks = [pick(0, 2), pick(1, 3), pick(4, 6), pick(5, 7)];
    let mut acc = [_mm512_setzero_ps(); R];
    let mut mins_total = [0f32; R];
    for (b, wb) in w.iter().enumerate() {
        // Past the last row's end too: a prefetch never faults.
        let ahead = (wb as *const WeightBlock)
            .cast::<i8>()
            .wrapping_add(PREFETCH_BYTES);
        _mm_prefetch::<_MM_HINT_T0>(ahead);
        _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(64));
        _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(128));
        let scales = _mm512_castsi128_si512(_mm_cvtepu8_epi16(_mm_loadl_epi64(
            wb.scales.as_ptr().cast(),
        )));
        let mut nibbles = [_mm512_setzero_si512(); 4];
        let mut weights = [_mm512_setzero_si512(); 4];
        for p in 0..2 {
            let q = _mm512_loadu_si512(wb.qs.as_ptr().add(64 * p).cast());
            nibbles[2 * p] = _mm512_and_si512(q, low_nibbles);
            nibbles[2 * p + 1] = _mm512_and_si512(_mm512_srli_epi16::<4>(q), low_nibbles);
            weights[2 * p] = _mm512_permutexvar_epi16(picks[2 * p], scales);
            weights[2 * p + 1] = _mm512_permutexvar_epi16(picks[2 * p + 1], scales);
        }
        for ((a, m), xr) in acc.iter_mut().zip(mins_total.iter_mut()).zip(x_rows) {
            let xb = &xr[b];
            let mut sums = _mm512_setzero_si512();
            for p in 0..2 {
                let x_low = _mm512_loadu_si512(xb.qs.as_ptr().add(128 * p).cast());
                let x_high = _mm512_loadu_si512(xb.qs.as_ptr().add(128 * p + 64).cast());
                let low =
                    _mm512_madd_epi16(_mm512_maddubs_epi16(nibbles[2 * p], x_low), weights[2 * p]);
                let high = _mm512_madd_epi16(
                    _mm512_maddubs_epi16(nibbles[2 * p + 1], x_high),
                    weights[2 * p + 1],
                );
                sums = _mm512_add_epi32(sums, _mm512_add_epi32(low, high));
            }
            *a = _mm512_fmadd_ps(_mm512_cvtepi32_ps(sums), _mm512_set1_ps(wb.d * xb.d), *a);
            let mins: i32 = wb
                .mins
                .iter()
                .zip(&xb.sums)
                .map(|(&mn, &sm)| mn as i32 * sm as i32)
                .sum();
            *m += wb.dmin * xb.d * mins as f32;
        }
    }
    for ((o, a), m) in out.iter_mut().zip(&acc).zip(&mins_total) {
        *o = _mm512_reduce_add_ps(*a) - m;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::q8::tests::values;
    use candle_core::quantized::k_quants::BlockQ8K;

    #[test]
    fn unpacked_blocks_give_candles_values() {
        let v = values(4 * 512, 7);
        let mut ggml = vec![BlockQ4K::zeros(); v.len() / SUPER];
        BlockQ4K::from_float(&v, &mut ggml);
        let mut want = vec![0f32; v.len()];
        BlockQ4K::to_float(&ggml, &mut want);
        let mut rows = Q4KRows::with_width(512);
        rows.push_rows(&v);
        assert_eq!(rows.rows(), 4);
        assert_eq!(rows.to_float(), want);
    }

    #[test]
    fn every_kernel_gives_candles_dot_product() {
        // One and several super-blocks per row; an all-zero weight row and activation row.
        for k in [256, 512, 2048] {
            let mut w_values = values(3 * k, 1);
            w_values[..k].iter_mut().for_each(|v| *v = 0.0);
            let mut x_values = values(2 * k, 2);
            x_values[k..].iter_mut().for_each(|v| *v = 0.0);
            let mut w = Q4KRows::with_width(k);
            w.push_rows(&w_values);
            let x = Q8KRows::quantize(&x_values, k);
            assert_eq!(x.rows(), 2);
            let mut w_ggml = vec![BlockQ4K::zeros(); w_values.len() / SUPER];
            BlockQ4K::from_float(&w_values, &mut w_ggml);
            let mut x_ggml = vec![BlockQ8K::zeros(); x_values.len() / SUPER];
            BlockQ8K::from_float(&x_values, &mut x_ggml);
            let per_row = k / SUPER;
            for j in 0..3 {
                let (mut portable, mut detected) = ([0f32; 2], [0f32; 2]);
                rows_dot_portable(&w, j, &x, &mut portable, 2);
                rows_dot()(&w, j, &x, &mut detected, 2);
                for r in 0..2 {
                    let want = BlockQ4K::vec_dot(
                        k,
                        &w_ggml[j * per_row..(j + 1) * per_row],
                        &x_ggml[r * per_row..(r + 1) * per_row],
                    );
                    for (name, got) in [("portable", portable[r]), ("detected", detected[r])] {
                        assert!(
                            (got - want).abs() <= 1e-5 * want.abs().max(1.0),
                            "{name} k {k} row {j}·{r}: {got} vs candle {want}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn a_rows_result_does_not_depend_on_the_rows_beside_it() {
        let k = 768;
        let mut w = Q4KRows::with_width(k);
        w.push_rows(&values(3 * k, 8));
        let inputs = values(ROWS * k, 9);
        let x = Q8KRows::quantize(&inputs, k);
        // Weight rows 1 and 2 against all the rows, output-major with a stride of ROWS.
        let mut all = [0f32; 2 * ROWS];
        rows_dot()(&w, 1, &x, &mut all, ROWS);
        for rows in 1..=ROWS {
            let some_x = Q8KRows::quantize(&inputs[..rows * k], k);
            let mut some = vec![0f32; 2 * rows];
            rows_dot()(&w, 1, &some_x, &mut some, rows);
            assert_eq!(some[..rows], all[..rows], "{rows} rows, output 1");
            assert_eq!(
                some[rows..],
                all[ROWS..ROWS + rows],
                "{rows} rows, output 2"
            );
        }
    }

    #[test]
    fn activations_round_like_ggml_and_keep_their_sums() {
        let v = values(512, 5);
        let x = Q8KRows::quantize(&v, 256);
        let mut ggml = vec![BlockQ8K::zeros(); 2];
        BlockQ8K::from_float(&v, &mut ggml);
        let mut back = vec![0f32; 512];
        BlockQ8K::to_float(&ggml, &mut back);
        for (b, block) in x.blocks.iter().enumerate() {
            for (s, place) in PLACE.iter().enumerate() {
                let at = place * SUB;
                let sub = &block.qs[at..at + SUB];
                assert_eq!(block.sums[s], sub.iter().map(|&q| q as i16).sum::<i16>());
                for (i, &q) in sub.iter().enumerate() {
                    let v = b * SUPER + s * SUB + i;
                    assert_eq!(q as f32 * block.d, back[v], "value {v}");
                }
            }
        }
    }
}
