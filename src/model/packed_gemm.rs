//! `x · Wᵀ` in f32 for a long prompt on AVX-512: a prefill chunk of hundreds of rows, the towers'
//! patches and frames. Both operands are packed and blocked for the caches, as BLIS does.
//!
//! `model::gemm` computes each output as one dot product along `k`: no packing, batch-invariant,
//! and the best layout for a few rows, but its tile of 3 weight rows × 8 input rows loads a vector
//! for every 2.7 FMAs and reduces each output across lanes, which holds it near 155 GFLOP/s on this
//! 2-core CPU. Here a micro-kernel keeps a tile of [`MR`] input rows × [`NR`] outputs in 28
//! registers and updates it by a rank-1 product per step of `k`: two vector loads of packed weights,
//! 14 input values broadcast inside the FMAs, 28 FMAs.
//!
//! Packing: the inputs once per call, in panels of `MR` rows stored `k`-major; the weights per task,
//! a block of [`KC`] steps × up to 12 panels of `NR` outputs at a time, stored `k`-major, by 16 × 16
//! transposes in registers. Within a task
//! a weight panel (`KC·NR` floats, 32 KB) stays in L1 while the input panels pass from L2 over it.
//! Outputs are summed over `k` in order, block after block. Measured in benches/RESULTS.md.

use std::cell::RefCell;

use rayon::prelude::*;

/// Input rows of a micro-tile: 14 × 2 accumulators, 2 weight vectors, of 32 registers.
const MR: usize = 14;
/// Outputs of a micro-tile: two vectors of 16.
const NR: usize = 32;
/// Steps of `k` per packed block: a weight panel of `KC × NR` floats is 32 KB, in L1.
const KC: usize = 256;
/// Weight panels per task at most: the packed weight block (`KC × 12·NR`, 384 KB) stays in L2
/// while all the task's rows pass.
const MAX_BLOCK_PANELS: usize = 12;
/// Input rows per task at most: their packed slice of `k` (`MC × KC`, 672 KB) stays in L2 beside
/// the weight block.
const MC: usize = MR * 48;

/// Whether [`matmul_t`] runs on this CPU (AVX-512F and VL, as `model::gemm`).
pub fn available() -> bool {
    super::gemm::available()
}

/// Row-major `out[r·n + j] = Σ_i x[r·k + i] · w[j·k + i]` for `x [rows, k]`, `w [n, k]` (a
/// linear layer's weight). Only on a CPU where [`available`] holds (otherwise `None`).
pub fn matmul_t(x: &[f32], w: &[f32], n: usize, k: usize) -> Option<Vec<f32>> {
    product(x, w, Order::Rows, n, k)
}

/// Row-major `out[r·n + j] = Σ_i x[r·k + i] · b[i·n + j]` for `x [rows, k]`, `b [k, n]` (attention's
/// values). Only on a CPU where [`available`] holds (otherwise `None`).
pub fn matmul(x: &[f32], b: &[f32], k: usize, n: usize) -> Option<Vec<f32>> {
    product(x, b, Order::Cols { n }, n, k)
}

fn product(x: &[f32], w: &[f32], order: Order, n: usize, k: usize) -> Option<Vec<f32>> {
    if !available() || k == 0 || !x.len().is_multiple_of(k) || w.len() != n * k {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    {
        Some(avx512::product(x, w, order, n, k))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = order;
        None
    }
}

/// How the second operand holds output `j`'s value at step `i` of `k`.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Order {
    /// `w [n, k]`: at `j·k + i`.
    Rows,
    /// `b [k, n]`: at `i·n + j`.
    Cols { n: usize },
}

/// The tasks of a product: blocks of rows × blocks of weight panels. The weight blocks come in a
/// multiple of the threads, of equal size where the panels allow, so that no thread idles at the
/// end; rows are split only when there are fewer weight blocks than threads (each row block packs
/// the weights again) or for L2.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Tasks {
    /// Input panels (of `MR` rows) per row block.
    panels_per_row_block: usize,
    row_blocks: usize,
    /// Weight panels (of `NR` outputs) per weight block.
    panels_per_col_block: usize,
    col_blocks: usize,
}

impl Tasks {
    fn new(rows: usize, n: usize, threads: usize) -> Self {
        let threads = threads.max(1);
        let (panels, col_panels) = (rows.div_ceil(MR).max(1), n.div_ceil(NR).max(1));
        let target = threads * col_panels.div_ceil(threads * MAX_BLOCK_PANELS);
        let panels_per_col_block = col_panels.div_ceil(target);
        let col_blocks = col_panels.div_ceil(panels_per_col_block);
        let for_threads = threads.div_ceil(col_blocks);
        let for_l2 = panels.div_ceil(MC / MR);
        let row_blocks = for_threads.max(for_l2).clamp(1, panels);
        let panels_per_row_block = panels.div_ceil(row_blocks);
        Self {
            panels_per_row_block,
            row_blocks: panels.div_ceil(panels_per_row_block),
            panels_per_col_block,
            col_blocks,
        }
    }
}

/// Packs `x [rows, k]` into panels of `MR` rows, `k`-major: panel `p` holds at `[i·MR + r]` the
/// value `x[(p·MR + r)·k + i]`, rows past the end zero. (The reference for the vector packing.)
#[cfg(test)]
fn pack_inputs(x: &[f32], rows: usize, k: usize) -> Vec<f32> {
    let panels = rows.div_ceil(MR);
    let mut packed = vec![0f32; panels * k * MR];
    packed
        .par_chunks_mut(k * MR)
        .enumerate()
        .for_each(|(p, panel)| {
            for r in 0..MR.min(rows - p * MR) {
                let src = &x[(p * MR + r) * k..(p * MR + r + 1) * k];
                for (i, &v) in src.iter().enumerate() {
                    panel[i * MR + r] = v;
                }
            }
        });
    packed
}

/// The part of the second operand (`w [n, k]` or `b [k, n]`) that one packed block holds: outputs
/// `c0..c1`, steps `pc..pc + kc` of `k`.
#[derive(Clone, Copy)]
struct WeightBlock<'a> {
    w: &'a [f32],
    order: Order,
    k: usize,
    c0: usize,
    c1: usize,
    pc: usize,
    kc: usize,
}

impl WeightBlock<'_> {
    /// Packs the block into panels of `NR` outputs, `k`-major: panel `q` holds at
    /// `[q·kc·NR + i·NR + c]` output `c0 + q·NR + c`'s value at step `pc + i`. The lanes of a last,
    /// partial panel keep what they held: they only reach outputs that are not stored. (The
    /// reference for the vector packing.)
    #[cfg(test)]
    fn pack_scalar(&self, dst: &mut [f32]) {
        self.for_each_panel(dst, |first, cols, panel| {
            self.pack_columns(first, 0..cols, 0, panel)
        });
    }

    /// `f(first output, outputs, panel)` for each panel of the block.
    fn for_each_panel(&self, dst: &mut [f32], mut f: impl FnMut(usize, usize, &mut [f32])) {
        for (q, panel) in dst.chunks_mut(self.kc * NR).enumerate() {
            let first = self.c0 + q * NR;
            if first >= self.c1 {
                break;
            }
            f(first, NR.min(self.c1 - first), panel);
        }
    }

    /// The panel's columns `cols` (outputs `first + c`) from step `from` of the block on, one value
    /// at a time.
    fn pack_columns(
        &self,
        first: usize,
        cols: std::ops::Range<usize>,
        from: usize,
        panel: &mut [f32],
    ) {
        for c in cols {
            for i in from..self.kc {
                panel[i * NR + c] = self.w[self.at(first + c, self.pc + i)];
            }
        }
    }

    /// Where output `j`'s value at step `i` is.
    fn at(&self, j: usize, i: usize) -> usize {
        match self.order {
            Order::Rows => j * self.k + i,
            Order::Cols { n } => i * n + j,
        }
    }
}

/// 64-byte lines, so that a packed weight panel's vectors never straddle two cache lines.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Line([f32; 16]);

thread_local! {
    /// Each thread's packed weight block, kept between calls.
    static WEIGHT_BLOCK: RefCell<Vec<Line>> = const { RefCell::new(Vec::new()) };
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::*;
    use seq_macro::seq;
    use std::arch::x86_64::*;

    /// A raw output pointer shared by the tasks: each writes only its own tile of rows × outputs.
    #[derive(Clone, Copy)]
    struct Out(*mut f32);
    // SAFETY: tasks write disjoint elements (their row block × their output block) and the buffer
    // outlives the parallel loop.
    unsafe impl Send for Out {}
    unsafe impl Sync for Out {}

    impl Out {
        /// The element at `offset` (a method, so that closures capture the whole `Out`).
        fn at(self, offset: usize) -> *mut f32 {
            self.0.wrapping_add(offset)
        }
    }

    pub(super) fn product(x: &[f32], w: &[f32], order: Order, n: usize, k: usize) -> Vec<f32> {
        let rows = x.len() / k;
        let len = rows * n;
        // Not zeroed: every output is stored once by the first block of `k` (a memset of it cost
        // more than the packing of the inputs).
        let mut out: Vec<f32> = Vec::with_capacity(len);
        if len == 0 {
            return out;
        }
        // SAFETY: `available()` checked AVX-512F.
        let a = unsafe { pack_inputs_avx512(x, rows, k) };
        let tasks = Tasks::new(rows, n, rayon::current_num_threads());
        let dst = Out(out.as_mut_ptr());
        let panels = rows.div_ceil(MR);
        (0..tasks.row_blocks * tasks.col_blocks)
            .into_par_iter()
            .for_each(|t| {
                let (rb, cb) = (t % tasks.row_blocks, t / tasks.row_blocks);
                let p0 = rb * tasks.panels_per_row_block;
                let p1 = (p0 + tasks.panels_per_row_block).min(panels);
                let block_cols = tasks.panels_per_col_block * NR;
                let (c0, c1) = (cb * block_cols, ((cb + 1) * block_cols).min(n));
                WEIGHT_BLOCK.with_borrow_mut(|block| {
                    let len = KC * block_cols;
                    if block.len() < len / 16 {
                        block.resize(len / 16, Line([0.0; 16]));
                    }
                    // SAFETY: the lines are plain floats, contiguous, at least `len` of them.
                    let b = unsafe {
                        std::slice::from_raw_parts_mut(block.as_mut_ptr().cast::<f32>(), len)
                    };
                    let mut pc = 0;
                    while pc < k {
                        let kc = KC.min(k - pc);
                        let block = WeightBlock {
                            w,
                            order,
                            k,
                            c0,
                            c1,
                            pc,
                            kc,
                        };
                        // SAFETY: `available()` checked AVX-512F.
                        unsafe { pack_avx512(&block, b) };
                        for q in 0..(c1 - c0).div_ceil(NR) {
                            let col = c0 + q * NR;
                            let cols = NR.min(c1 - col);
                            for p in p0..p1 {
                                let r0 = p * MR;
                                // SAFETY: `available()` checked AVX-512F and VL; the panels hold
                                // `kc` steps from these offsets (`a`: panel p of `k·MR`, `b`: panel
                                // q of `kc·NR`), and rows r0.. (< rows) × outputs col..col + cols
                                // (≤ n) are this task's alone.
                                unsafe {
                                    tile(
                                        kc,
                                        a.as_ptr().add(p * k * MR + pc * MR),
                                        b.as_ptr().add(q * kc * NR),
                                        dst.at(r0 * n + col),
                                        n,
                                        MR.min(rows - r0),
                                        cols,
                                        pc > 0,
                                    )
                                };
                            }
                        }
                        pc += kc;
                    }
                });
            });
        // SAFETY: the tasks stored all `rows × n` outputs (their blocks tile them, `k` ≥ 1).
        unsafe { out.set_len(len) };
        out
    }

    /// The inputs' panels (as `pack_inputs`): 16 steps of `k` at a time by a transpose in
    /// registers, the panels' lanes written once (padding rows with zeros), none zeroed before.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn pack_inputs_avx512(x: &[f32], rows: usize, k: usize) -> Vec<f32> {
        let len = rows.div_ceil(MR) * k * MR;
        let mut packed: Vec<f32> = Vec::with_capacity(len);
        packed.spare_capacity_mut()[..len]
            .par_chunks_mut(k * MR)
            .enumerate()
            .for_each(|(p, panel)| {
                let count = MR.min(rows - p * MR);
                let src = &x[p * MR * k..(p * MR + count) * k];
                // SAFETY: AVX-512F as above; `panel` has room for `k·MR` floats and `src` holds
                // `count` rows of `k`.
                unsafe { pack_input_panel(src, count, k, panel.as_mut_ptr().cast::<f32>()) }
            });
        // SAFETY: each panel wrote all its `k·MR` values.
        packed.set_len(len);
        packed
    }

    /// One panel: `count` ≤ `MR` rows of `k` at `src` into `dst[i·MR + r]`, rows past `count` zero.
    #[target_feature(enable = "avx512f")]
    unsafe fn pack_input_panel(src: &[f32], count: usize, k: usize, dst: *mut f32) {
        let lanes = ((1u32 << MR) - 1) as __mmask16;
        let mut i = 0;
        while i + 16 <= k {
            let rows: [__m512; 16] = std::array::from_fn(|r| {
                if r < count {
                    _mm512_loadu_ps(src.as_ptr().add(r * k + i))
                } else {
                    _mm512_setzero_ps()
                }
            });
            for (t, v) in transpose16(rows).iter().enumerate() {
                _mm512_mask_storeu_ps(dst.add((i + t) * MR), lanes, *v);
            }
            i += 16;
        }
        for i in i..k {
            for r in 0..MR {
                *dst.add(i * MR + r) = if r < count { src[r * k + i] } else { 0.0 };
            }
        }
    }

    /// [`WeightBlock::pack_scalar`], 16 outputs × 16 steps at a time: 16 row loads, a transpose in
    /// registers, 16 stores (the scalar copy's strided stores cost a third of the products).
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn pack_avx512(block: &WeightBlock, dst: &mut [f32]) {
        let (k, kc) = (block.k, block.kc);
        if let Order::Cols { n } = block.order {
            // Already `k`-major: a copy of each step's outputs.
            block.for_each_panel(dst, |first, cols, panel| {
                for i in 0..kc {
                    let src = (block.pc + i) * n + first;
                    panel[i * NR..i * NR + cols].copy_from_slice(&block.w[src..src + cols]);
                }
            });
            return;
        }
        block.for_each_panel(dst, |first, cols, panel| {
            for g0 in [0, 16] {
                if cols < g0 + 16 {
                    block.pack_columns(first, g0.min(cols)..cols, 0, panel);
                    break;
                }
                let src = block.w.as_ptr().add((first + g0) * k + block.pc);
                let mut i = 0;
                while i + 16 <= kc {
                    let rows: [__m512; 16] =
                        std::array::from_fn(|c| _mm512_loadu_ps(src.add(c * k + i)));
                    let steps = transpose16(rows);
                    for (t, v) in steps.iter().enumerate() {
                        _mm512_storeu_ps(panel.as_mut_ptr().add((i + t) * NR + g0), *v);
                    }
                    i += 16;
                }
                block.pack_columns(first, g0..g0 + 16, i, panel);
            }
        });
    }

    /// The transpose of a 16 × 16 matrix held as 16 rows: unpacks of pairs of floats, of pairs
    /// of doubles, then two rounds of 128-bit lane shuffles.
    #[inline(always)]
    unsafe fn transpose16(r: [__m512; 16]) -> [__m512; 16] {
        let t: [__m512; 16] = std::array::from_fn(|i| {
            let (a, b) = (r[i / 2 * 2], r[i / 2 * 2 + 1]);
            if i % 2 == 0 {
                _mm512_unpacklo_ps(a, b)
            } else {
                _mm512_unpackhi_ps(a, b)
            }
        });
        // Within each group of 4 rows: t0 t1 t2 t3 → pairs of doubles.
        let u: [__m512; 16] = std::array::from_fn(|i| {
            let g = i / 4 * 4;
            let (a, b) = match i % 4 {
                0 | 1 => (t[g], t[g + 2]),
                _ => (t[g + 1], t[g + 3]),
            };
            let (a, b) = (_mm512_castps_pd(a), _mm512_castps_pd(b));
            _mm512_castpd_ps(if i % 2 == 0 {
                _mm512_unpacklo_pd(a, b)
            } else {
                _mm512_unpackhi_pd(a, b)
            })
        });
        // Groups of 8 rows: 128-bit lanes 0, 2 (0x88) and 1, 3 (0xdd) of rows i and i + 4.
        let v: [__m512; 16] = std::array::from_fn(|i| {
            let g = i / 8 * 8;
            let j = i % 4;
            if i % 8 < 4 {
                _mm512_shuffle_f32x4::<0x88>(u[g + j], u[g + j + 4])
            } else {
                _mm512_shuffle_f32x4::<0xdd>(u[g + j], u[g + j + 4])
            }
        });
        std::array::from_fn(|i| {
            let j = i % 8;
            if i < 8 {
                _mm512_shuffle_f32x4::<0x88>(v[j], v[j + 8])
            } else {
                _mm512_shuffle_f32x4::<0xdd>(v[j], v[j + 8])
            }
        })
    }

    seq!(M in 0..14 {
        /// `MR × NR` outputs at `c` (row stride `ldc`) from `kc` steps of packed inputs `a` and
        /// weights `b`; only `rows × cols` of them are stored, added to what is there when `add`.
        /// Each accumulator is its own variable (`seq!`): arrays of vectors were kept on the stack.
        #[allow(clippy::too_many_arguments, clippy::erasing_op, clippy::identity_op)]
        #[target_feature(enable = "avx512f,avx512vl")]
        unsafe fn tile(
            kc: usize,
            a: *const f32,
            b: *const f32,
            c: *mut f32,
            ldc: usize,
            rows: usize,
            cols: usize,
            add: bool,
        ) {
            let z = _mm512_setzero_ps();
            #( let (mut lo~M, mut hi~M) = (z, z); )*
            let (mut ap, mut bp) = (a, b);
            for _ in 0..kc {
                let b0 = _mm512_load_ps(bp);
                let b1 = _mm512_load_ps(bp.add(16));
                #(
                    let av = _mm512_set1_ps(*ap.add(M));
                    lo~M = _mm512_fmadd_ps(av, b0, lo~M);
                    hi~M = _mm512_fmadd_ps(av, b1, hi~M);
                )*
                ap = ap.add(MR);
                bp = bp.add(NR);
            }
            let lo_mask = ((1u64 << cols.min(16)) - 1) as __mmask16;
            let hi_mask = ((1u64 << cols.saturating_sub(16)) - 1) as __mmask16;
            #(
                if M < rows {
                    let row = c.add(M * ldc);
                    let (mut lo, mut hi) = (lo~M, hi~M);
                    if add {
                        lo = _mm512_add_ps(lo, _mm512_maskz_loadu_ps(lo_mask, row));
                        hi = _mm512_add_ps(hi, _mm512_maskz_loadu_ps(hi_mask, row.add(16)));
                    }
                    _mm512_mask_storeu_ps(row, lo_mask, lo);
                    _mm512_mask_storeu_ps(row.add(16), hi_mask, hi);
                }
            )*
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::gemm::tests::{assert_plain_product, values};

    #[test]
    fn matches_a_plain_sum_for_every_remainder() {
        if !available() {
            return;
        }
        // Remainders in the rows (partial panels, one row), in n (a partial weight panel, fewer
        // than 16 outputs), in k (a short last block); several row and output blocks.
        for (rows, k, n) in [
            (1, 5, 1),
            (15, 300, 33),
            (29, 513, 17),
            (200, 64, 530),
            (400, 257, 70),
            (14, 16, 32),
        ] {
            let (x, w) = (values(rows * k, 1), values(n * k, 2));
            let got = matmul_t(&x, &w, n, k).expect("avx512");
            assert_plain_product(&got, &x, &w, n, k);
        }
    }

    #[test]
    fn a_row_major_second_operand_gives_the_same_product() {
        if !available() {
            return;
        }
        for (rows, k, n) in [(1, 5, 1), (30, 300, 64), (200, 513, 70)] {
            let (x, w) = (values(rows * k, 7), values(n * k, 8));
            let b: Vec<f32> = (0..k * n).map(|t| w[(t % n) * k + t / n]).collect();
            let want = matmul_t(&x, &w, n, k).expect("avx512");
            assert_eq!(
                matmul(&x, &b, k, n).expect("avx512"),
                want,
                "rows {rows} k {k} n {n}"
            );
        }
    }

    #[test]
    fn the_vector_packing_matches_the_scalar_one() {
        if !available() {
            return;
        }
        let (n, k) = (100, 300);
        let w = values(n * k, 5);
        // Whole and partial panels, partial groups of 16 outputs, a short last block of `k`.
        for order in [Order::Rows, Order::Cols { n }] {
            for (c0, c1, pc, kc) in [
                (0, 64, 0, 256),
                (32, 100, 256, 44),
                (60, 77, 3, 35),
                (96, 100, 0, 16),
            ] {
                let block = WeightBlock {
                    w: &w,
                    order,
                    k,
                    c0,
                    c1,
                    pc,
                    kc,
                };
                let len = kc * (c1 - c0).div_ceil(NR) * NR;
                let (mut want, mut got) = (vec![0f32; len], vec![0f32; len]);
                block.pack_scalar(&mut want);
                // SAFETY: `available()` checked AVX-512F.
                unsafe { avx512::pack_avx512(&block, &mut got) };
                assert_eq!(
                    got,
                    want,
                    "{order:?}: outputs {c0}..{c1}, steps {pc}..{}",
                    pc + kc
                );
            }
        }
    }

    #[test]
    fn the_vector_input_packing_matches_the_scalar_one() {
        if !available() {
            return;
        }
        for (rows, k) in [(1, 5), (14, 16), (15, 300), (29, 33), (3, 16)] {
            let x = values(rows * k, 6);
            // SAFETY: `available()` checked AVX-512F.
            let got = unsafe { avx512::pack_inputs_avx512(&x, rows, k) };
            assert_eq!(got, pack_inputs(&x, rows, k), "rows {rows} k {k}");
        }
    }

    #[test]
    fn tasks_cover_every_panel_once_and_give_both_threads_work() {
        for (rows, n, threads) in [
            (1, 1, 2),
            (472, 1024, 2),
            (472, 2816, 2),
            (472, 256, 2),
            (5000, 4096, 2),
            (700, 11008, 16),
        ] {
            let t = Tasks::new(rows, n, threads);
            let panels = rows.div_ceil(MR);
            let col_panels = n.div_ceil(NR);
            assert!(t.panels_per_row_block * t.row_blocks >= panels, "{t:?}");
            assert!(
                t.panels_per_row_block * (t.row_blocks - 1) < panels,
                "{t:?}"
            );
            assert!(t.panels_per_row_block * MR <= MC, "{t:?}");
            assert!(t.panels_per_col_block * t.col_blocks >= col_panels, "{t:?}");
            assert!(
                t.panels_per_col_block * (t.col_blocks - 1) < col_panels,
                "{t:?}"
            );
            assert!(t.panels_per_col_block <= MAX_BLOCK_PANELS, "{t:?}");
            assert!(
                t.row_blocks * t.col_blocks >= threads.min(panels * col_panels),
                "{t:?}"
            );
        }
    }
}
