//! `x · Wᵀ` in f32 for a row-major weight `W [n, k]` on AVX-512: one kernel for every row count
//! `model::linear` hands it, a decode step of one sequence, a batched step of eight, a step with a
//! prompt chunk beside them.
//!
//! Each output is a dot product of a weight row with an input row, summed the same way whatever
//! the number of rows: 16 lanes along `k`, chunk after chunk, then one fixed reduction. So a token's
//! logits do not depend on which other sequences share its step or on how its prompt was chunked
//! (batch invariance), and no weight needs repacking (a tied LM head stays the embedding's tensor).
//!
//! The kernel computes a tile of 3 weight rows × `R` ≤ 8 input rows in `3·R` registers: per 16
//! values of `k` it loads `3 + R` vectors for `3·R` fused multiply-adds, so with 8 rows the FMA
//! units, not the loads, bound it, and it prefetches the next tile's weights while it computes.
//! Outputs are split over rayon's threads by groups of weight rows small enough to stay in L2
//! while every block of 8 input rows passes over them; a weight is read from memory once per call.
//! Measured against candle's GEMM and for the batched decode step in benches/RESULTS.md.

use rayon::prelude::*;

/// Input rows per tile: the batch of a decode step of the default `--max-batch-size`.
const ROWS: usize = 8;
/// Weight bytes a task keeps in L2 while all input blocks pass (a prefill); decode steps split finer.
const GROUP_BYTES: usize = 384 << 10;
/// Outputs per task at most (decode: enough tasks for the threads, each a few hundred KB).
const MAX_GROUP: usize = 256;
/// Weight rows whose partial sums stay in L1 together (8 rows of 30 sums: 15 KB; tiles of 3).
const SUB: usize = 30;
/// Bytes of input rows a slice of `k` covers: they stay in L1 beside the weight lines passing.
const SLICE_BYTES: usize = 32 << 10;

/// Whether [`matmul_t`] runs on this CPU.
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // VL too: without it the compiler leaves zmm16–31 unused in the tiles and spills.
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Row-major `out[r·n + j] = Σ_i x[r·k + i] · w[j·k + i]` for `x [rows, k]`, `w [n, k]`. Only on
/// a CPU where [`available`] holds (otherwise `None`).
pub fn matmul_t(x: &[f32], w: &[f32], n: usize, k: usize) -> Option<Vec<f32>> {
    if !available() || k == 0 || !x.len().is_multiple_of(k) || w.len() != n * k {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    {
        Some(avx512::matmul_t(x, w, n, k))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        None
    }
}

/// Weight rows per task: the L2 group for a prefill, fewer for a decode step so that both threads
/// get work (a multiple of the sub-group, so that tiles of 3 rows do not straddle tasks).
fn group_rows(rows: usize, n: usize, k: usize) -> usize {
    let l2 = (GROUP_BYTES / (4 * k.max(1))).clamp(SUB, MAX_GROUP);
    let group = if rows <= ROWS { l2.min(2 * SUB) } else { l2 };
    let group = (group / SUB).max(1) * SUB;
    group.min(n.max(1))
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::*;
    use crate::model::row_tiles::for_row_count;
    use seq_macro::seq;
    use std::arch::x86_64::*;

    /// A raw output pointer shared by the tasks: each writes only its own columns.
    #[derive(Clone, Copy)]
    struct Out(*mut f32);
    // SAFETY: tasks write disjoint elements (their own weight rows' columns) and the buffer
    // outlives the parallel loop.
    unsafe impl Send for Out {}
    unsafe impl Sync for Out {}

    pub(super) fn matmul_t(x: &[f32], w: &[f32], n: usize, k: usize) -> Vec<f32> {
        let rows = x.len() / k;
        let mut out = vec![0f32; rows * n];
        if rows == 0 || n == 0 {
            return out;
        }
        let group = group_rows(rows, n, k);
        let dst = Out(out.as_mut_ptr());
        (0..n.div_ceil(group)).into_par_iter().for_each(|g| {
            let first = g * group;
            let last = (first + group).min(n);
            for r0 in (0..rows).step_by(ROWS) {
                let r1 = (r0 + ROWS).min(rows);
                // SAFETY: `available()` checked AVX-512F and VL; every index is in bounds of `x`,
                // `w` and `out` (rows r0..r1 < rows, weight rows first..last ≤ n), and this task
                // alone writes columns first..last.
                unsafe { block(x, w, k, n, r0, r1, first, last, dst) };
            }
        });
        out
    }

    /// Outputs of input rows `r0..r1` (≤ 8) against weight rows `first..last`.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f,avx512vl")]
    unsafe fn block(
        x: &[f32],
        w: &[f32],
        k: usize,
        n: usize,
        r0: usize,
        r1: usize,
        first: usize,
        last: usize,
        out: Out,
    ) {
        let xp = x.as_ptr().add(r0 * k);
        let op = out.0.add(r0 * n);
        for_row_count!(r1 - r0, R => rows_of::<R>(w, xp, k, n, first, last, op))
    }

    /// Weight rows `first..last` against `R` input rows at `xp`, in sub-groups of [`SUB`] rows
    /// and slices of `k` whose `R` input rows fill [`SLICE_BYTES`]: the slice of the inputs and the
    /// sub-group's partial sums (≤ 15 KB) stay in L1 while its weight rows pass three at a time (the
    /// rest one by one). Without the slicing, 8 input rows of a 2816-wide product (90 KB) came
    /// from L2 at every chunk; a product narrow enough is one slice, so its weights stream in
    /// order.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx512f,avx512vl")]
    unsafe fn rows_of<const R: usize>(
        w: &[f32],
        xp: *const f32,
        k: usize,
        n: usize,
        first: usize,
        last: usize,
        op: *mut f32,
    ) {
        // R sums per weight row of the sub-group.
        let mut partial = [_mm512_setzero_ps(); ROWS * SUB];
        let kc = (SLICE_BYTES / (4 * R)) / 16 * 16;
        let mut sub = first;
        while sub < last {
            let sub_end = (sub + SUB).min(last);
            let mut k0 = 0;
            while k0 < k {
                let k1 = (k0 + kc).min(k);
                let slice = Slice {
                    k0,
                    k1,
                    first: k0 == 0,
                    last: k1 == k,
                };
                let mut j = sub;
                let mut p = partial.as_mut_ptr();
                while j + 3 <= sub_end {
                    tile::<R, 3>(w.as_ptr().add(j * k), xp, k, n, op.add(j), p, slice);
                    j += 3;
                    p = p.add(3 * R);
                }
                while j < sub_end {
                    tile::<R, 1>(w.as_ptr().add(j * k), xp, k, n, op.add(j), p, slice);
                    j += 1;
                    p = p.add(R);
                }
                k0 = k1;
            }
            sub = sub_end;
        }
    }

    /// The part of `k` a tile call covers, and whether it starts or ends the sums.
    #[derive(Clone, Copy)]
    struct Slice {
        k0: usize,
        k1: usize,
        first: bool,
        last: bool,
    }

    /// `J` ∈ {1, 3} weight rows at `wp` × `R` ∈ 1..=8 input rows at `xp` (both of stride `k`),
    /// over `slice` of `k`; the running sums come from and go to `partial` (`J·R` vectors), and
    /// after the last slice output (j, r) goes to `op[r·n + j]`.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx512f,avx512vl")]
    unsafe fn tile<const R: usize, const J: usize>(
        wp: *const f32,
        xp: *const f32,
        k: usize,
        n: usize,
        op: *mut f32,
        partial: *mut __m512,
        slice: Slice,
    ) {
        macro_rules! dispatch {
            ($($rows:literal => $three:ident, $one:ident;)*) => {
                match R {
                    $($rows => if J == 3 {
                        $three(wp, xp, k, n, op, partial, slice)
                    } else {
                        $one(wp, xp, k, n, op, partial, slice)
                    },)*
                    _ => unreachable!("tiles have 1 to 8 input rows"),
                }
            };
        }
        dispatch! {
            1 => tile3_1, tile1_1; 2 => tile3_2, tile1_2; 3 => tile3_3, tile1_3;
            4 => tile3_4, tile1_4; 5 => tile3_5, tile1_5; 6 => tile3_6, tile1_6;
            7 => tile3_7, tile1_7; 8 => tile3_8, tile1_8;
        }
    }

    /// The tile functions, per number of input rows: three weight rows (`tile3_*`) and one
    /// (`tile1_*`, the rows left over). Each (j, r) sums 16 lanes chunk by chunk (the last chunk
    /// masked), then reduces them in a fixed order: the same value for any number of rows or
    /// slicing. Three weight rows × 8 keep 24 accumulators, the three weight vectors and an input
    /// vector in registers; each accumulator is its own variable (`seq!`): arrays of vectors were
    /// partly kept on the stack by the compiler.
    macro_rules! tiles {
        ($($three:ident, $one:ident, $rows:literal;)*) => { $(
            seq!(R in 0..$rows {
                #[allow(clippy::too_many_arguments)]
                #[inline]
                #[target_feature(enable = "avx512f,avx512vl")]
                unsafe fn $three(
                    wp: *const f32,
                    xp: *const f32,
                    k: usize,
                    n: usize,
                    op: *mut f32,
                    partial: *mut __m512,
                    slice: Slice,
                ) {
                    let z = _mm512_setzero_ps();
                    #( let (mut a~R, mut b~R, mut c~R) = (z, z, z); )*
                    if !slice.first {
                        #(
                            a~R = *partial.add(R);
                            b~R = *partial.add($rows + R);
                            c~R = *partial.add(2 * $rows + R);
                        )*
                    }
                    let (w1, w2) = (wp.add(k), wp.add(2 * k));
                    // The next tile's lines at the same offset, a tile ahead, into L2: the weights
                    // come from memory while this tile's FMAs run. (Into L1 — T0 — the 8-row LM
                    // head took 28.6 ms instead of 22.7: the misses outran L1's fill buffers. A
                    // hint: past the last row it points nowhere, which a prefetch may.)
                    let ahead = wp.wrapping_add(3 * k);
                    let full_end = slice.k0 + (slice.k1 - slice.k0) / 16 * 16;
                    let mut off = slice.k0;
                    while off < full_end {
                        _mm_prefetch::<_MM_HINT_T1>(ahead.wrapping_add(off).cast());
                        _mm_prefetch::<_MM_HINT_T1>(ahead.wrapping_add(k + off).cast());
                        _mm_prefetch::<_MM_HINT_T1>(ahead.wrapping_add(2 * k + off).cast());
                        let wa = _mm512_loadu_ps(wp.add(off));
                        let wb = _mm512_loadu_ps(w1.add(off));
                        let wc = _mm512_loadu_ps(w2.add(off));
                        #(
                            let xv = _mm512_loadu_ps(xp.add(R * k + off));
                            a~R = _mm512_fmadd_ps(wa, xv, a~R);
                            b~R = _mm512_fmadd_ps(wb, xv, b~R);
                            c~R = _mm512_fmadd_ps(wc, xv, c~R);
                        )*
                        off += 16;
                    }
                    if off < slice.k1 {
                        let mask = ((1u32 << (slice.k1 - off)) - 1) as __mmask16;
                        let wa = _mm512_maskz_loadu_ps(mask, wp.add(off));
                        let wb = _mm512_maskz_loadu_ps(mask, w1.add(off));
                        let wc = _mm512_maskz_loadu_ps(mask, w2.add(off));
                        #(
                            let xv = _mm512_maskz_loadu_ps(mask, xp.add(R * k + off));
                            a~R = _mm512_fmadd_ps(wa, xv, a~R);
                            b~R = _mm512_fmadd_ps(wb, xv, b~R);
                            c~R = _mm512_fmadd_ps(wc, xv, c~R);
                        )*
                    }
                    if slice.last {
                        #(
                            *op.add(R * n) = _mm512_reduce_add_ps(a~R);
                            *op.add(R * n + 1) = _mm512_reduce_add_ps(b~R);
                            *op.add(R * n + 2) = _mm512_reduce_add_ps(c~R);
                        )*
                    } else {
                        #(
                            *partial.add(R) = a~R;
                            *partial.add($rows + R) = b~R;
                            *partial.add(2 * $rows + R) = c~R;
                        )*
                    }
                }

                #[allow(clippy::too_many_arguments)]
                #[inline]
                #[target_feature(enable = "avx512f,avx512vl")]
                unsafe fn $one(
                    wp: *const f32,
                    xp: *const f32,
                    k: usize,
                    n: usize,
                    op: *mut f32,
                    partial: *mut __m512,
                    slice: Slice,
                ) {
                    let z = _mm512_setzero_ps();
                    #( let mut a~R = z; )*
                    if !slice.first {
                        #( a~R = *partial.add(R); )*
                    }
                    let full_end = slice.k0 + (slice.k1 - slice.k0) / 16 * 16;
                    let mut off = slice.k0;
                    while off < full_end {
                        let wa = _mm512_loadu_ps(wp.add(off));
                        #( a~R = _mm512_fmadd_ps(wa, _mm512_loadu_ps(xp.add(R * k + off)), a~R); )*
                        off += 16;
                    }
                    if off < slice.k1 {
                        let mask = ((1u32 << (slice.k1 - off)) - 1) as __mmask16;
                        let wa = _mm512_maskz_loadu_ps(mask, wp.add(off));
                        #(
                            let xv = _mm512_maskz_loadu_ps(mask, xp.add(R * k + off));
                            a~R = _mm512_fmadd_ps(wa, xv, a~R);
                        )*
                    }
                    if slice.last {
                        #( *op.add(R * n) = _mm512_reduce_add_ps(a~R); )*
                    } else {
                        #( *partial.add(R) = a~R; )*
                    }
                }
            });
        )* };
    }

    tiles! {
        tile3_1, tile1_1, 1; tile3_2, tile1_2, 2; tile3_3, tile1_3, 3; tile3_4, tile1_4, 4;
        tile3_5, tile1_5, 5; tile3_6, tile1_6, 6; tile3_7, tile1_7, 7; tile3_8, tile1_8, 8;
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Deterministic values in [-1.22, 1.22], shared with `model::packed_gemm`'s tests.
    pub(crate) fn values(len: usize, seed: usize) -> Vec<f32> {
        (0..len)
            .map(|i| (((i * 37 + seed * 11) % 101) as f32 - 50.0) / 41.0)
            .collect()
    }

    /// `got [rows, n]` equals `x [rows, k] · w [n, k]ᵀ` summed in f64, within 1e-4 relative.
    pub(crate) fn assert_plain_product(got: &[f32], x: &[f32], w: &[f32], n: usize, k: usize) {
        let rows = x.len() / k;
        for r in 0..rows {
            for j in 0..n {
                let want: f64 = (0..k)
                    .map(|i| x[r * k + i] as f64 * w[j * k + i] as f64)
                    .sum();
                let g = got[r * n + j] as f64;
                assert!(
                    (g - want).abs() < 1e-4 * want.abs().max(1.0),
                    "rows {rows} k {k} n {n} at ({r}, {j}): {g} vs {want}"
                );
            }
        }
    }

    #[test]
    fn matches_a_plain_sum_for_every_row_count_and_remainder() {
        if !available() {
            return;
        }
        // Remainders in k (masked chunk), in n (single-row tiles), in the rows (short blocks).
        for (rows, k, n) in [
            (1, 1029, 131),
            (5, 64, 200),
            (8, 7, 65),
            (19, 100, 77),
            (3, 16, 1),
        ] {
            let (x, w) = (values(rows * k, 1), values(n * k, 2));
            let got = matmul_t(&x, &w, n, k).expect("avx512");
            assert_plain_product(&got, &x, &w, n, k);
        }
    }

    #[test]
    fn a_row_gets_the_same_bits_whatever_rows_share_the_call() {
        if !available() {
            return;
        }
        let (k, n) = (300, 97);
        let w = values(n * k, 3);
        let x = values(21 * k, 4);
        let alone: Vec<Vec<f32>> = (0..21)
            .map(|r| matmul_t(&x[r * k..(r + 1) * k], &w, n, k).expect("avx512"))
            .collect();
        for rows in [2, 7, 8, 9, 21] {
            let together = matmul_t(&x[..rows * k], &w, n, k).expect("avx512");
            for (r, want) in alone.iter().take(rows).enumerate() {
                assert_eq!(
                    &together[r * n..(r + 1) * n],
                    &want[..],
                    "row {r} of {rows}"
                );
            }
        }
    }
}
