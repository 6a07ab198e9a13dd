//! A linear layer whose few-row products on the CPU use a bandwidth-bound GEMV.
//!
//! Decoding multiplies one hidden row by every weight matrix of the decoder and by the LM head;
//! candle's CPU matmul reaches about 9.5 GB/s of weights for that shape where torch reaches ~25 GB/s
//! (SPEC §15). Each output here is a dot product of a contiguous weight row with the input, spread
//! over rayon's threads, so the loop streams the weights once at memory speed. More rows (prefill,
//! the encoders) and every other device keep candle's matmul.

use candle_core::{CpuStorage, CustomOp2, DType, Device, Layout, Module, Result, Shape, Tensor};
use rayon::prelude::*;

/// Up to this many input rows take the GEMV path (a batched decode step of the default
/// `--max-batch-size`); each weight row is read once for all of them.
pub const GEMV_MAX_ROWS: usize = 8;
/// Outputs per parallel task: a few hundred KB of weights, enough to amortise the scheduling.
const OUTPUTS_PER_TASK: usize = 64;

/// `y = x Wᵀ + b` with `W` `[out, in]`, as `candle_nn::Linear`.
#[derive(Debug, Clone)]
pub struct Linear {
    inner: candle_nn::Linear,
    /// The weight qualifies for the GEMV path (CPU, f32, contiguous).
    gemv: bool,
}

impl Linear {
    pub fn new(inner: candle_nn::Linear) -> Self {
        let w = inner.weight();
        let gemv = matches!(w.device(), Device::Cpu)
            && w.dtype() == DType::F32
            && w.is_contiguous()
            && gemv_enabled();
        Self { inner, gemv }
    }

    pub fn weight(&self) -> &Tensor {
        self.inner.weight()
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let rows = x.elem_count() / x.dim(candle_core::D::Minus1)?.max(1);
        if !(self.gemv && x.dtype() == DType::F32 && rows <= GEMV_MAX_ROWS) {
            return self.inner.forward(x);
        }
        let y = x
            .contiguous()?
            .apply_op2_no_bwd(self.inner.weight(), &Gemv)?;
        match self.inner.bias() {
            Some(b) => y.broadcast_add(b),
            None => Ok(y),
        }
    }
}

/// `ECHOVLA_GEMV=0` keeps candle's matmul everywhere (read when a layer is built): for A/B
/// measurements, and a way around the kernel should it ever misbehave on a machine.
fn gemv_enabled() -> bool {
    std::env::var("ECHOVLA_GEMV").map_or(true, |v| v != "0")
}

/// `candle_nn::linear`: weight `[out, in]` and bias under `vb`.
pub fn linear(in_dim: usize, out_dim: usize, vb: candle_nn::VarBuilder) -> Result<Linear> {
    candle_nn::linear(in_dim, out_dim, vb).map(Linear::new)
}

/// `candle_nn::linear_no_bias`.
pub fn linear_no_bias(in_dim: usize, out_dim: usize, vb: candle_nn::VarBuilder) -> Result<Linear> {
    candle_nn::linear_no_bias(in_dim, out_dim, vb).map(Linear::new)
}

/// `x [.., k] · W [n, k]ᵀ → [.., n]`, both contiguous f32 on the CPU.
struct Gemv;

impl CustomOp2 for Gemv {
    fn name(&self) -> &'static str {
        "gemv-f32"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        w: &CpuStorage,
        w_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(x), CpuStorage::F32(w)) = (x, w) else {
            candle_core::bail!("gemv-f32 needs f32 operands")
        };
        let (Some((x0, x1)), Some((w0, w1))) =
            (x_layout.contiguous_offsets(), w_layout.contiguous_offsets())
        else {
            candle_core::bail!("gemv-f32 needs contiguous operands")
        };
        let (n, k) = w_layout.shape().dims2()?;
        let x_dims = x_layout.shape().dims();
        if x_dims.last() != Some(&k) {
            candle_core::bail!("gemv-f32: input {:?} against weight [{n}, {k}]", x_dims)
        }
        let out = gemv(&x[x0..x1], &w[w0..w1], n, k);
        let mut dims = x_dims.to_vec();
        if let Some(last) = dims.last_mut() {
            *last = n;
        }
        Ok((CpuStorage::F32(out), Shape::from(dims)))
    }
}

/// Row-major `out[r·n + j] = Σ_i x[r·k + i] · w[j·k + i]`.
fn gemv(x: &[f32], w: &[f32], n: usize, k: usize) -> Vec<f32> {
    let rows = x.len() / k.max(1);
    let dot = dot_kernel();
    // Column-major while computing (outputs of one task contiguous), transposed at the end.
    let mut by_output = vec![0f32; n * rows];
    by_output
        .par_chunks_mut(OUTPUTS_PER_TASK * rows)
        .enumerate()
        .for_each(|(task, out)| {
            let first = task * OUTPUTS_PER_TASK;
            for (o, slots) in out.chunks_mut(rows).enumerate() {
                let j = first + o;
                let w_row = &w[j * k..(j + 1) * k];
                for (r, slot) in slots.iter_mut().enumerate() {
                    *slot = dot(w_row, &x[r * k..(r + 1) * k]);
                }
            }
        });
    if rows == 1 {
        return by_output;
    }
    let mut out = vec![0f32; n * rows];
    for j in 0..n {
        for r in 0..rows {
            out[r * n + j] = by_output[j * rows + r];
        }
    }
    out
}

type DotFn = fn(&[f32], &[f32]) -> f32;

/// The widest dot product this CPU runs: AVX2 + FMA when present (the common case on servers),
/// else the portable one, which the compiler vectorises for the baseline target (SSE2).
fn dot_kernel() -> DotFn {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return dot_avx2_fma;
        }
    }
    dot_portable
}

fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    dot_lanes::<16, false>(a, b)
}

#[cfg(target_arch = "x86_64")]
fn dot_avx2_fma(a: &[f32], b: &[f32]) -> f32 {
    #[target_feature(enable = "avx2,fma")]
    fn inner(a: &[f32], b: &[f32]) -> f32 {
        dot_lanes::<32, true>(a, b)
    }
    // SAFETY: `dot_kernel` hands this out only after detecting AVX2 and FMA on this CPU.
    unsafe { inner(a, b) }
}

/// `LANES` independent partial sums so that the compiler vectorises the loop (float addition is
/// not reassociated on its own); with `FMA` each step is one fused multiply-add (only where the
/// target has FMA: elsewhere `mul_add` is a library call).
#[inline(always)]
fn dot_lanes<const LANES: usize, const FMA: bool>(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let (a_chunks, b_chunks) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (a_rest, b_rest) = (a_chunks.remainder(), b_chunks.remainder());
    for (ca, cb) in a_chunks.zip(b_chunks) {
        for i in 0..LANES {
            acc[i] = if FMA {
                ca[i].mul_add(cb[i], acc[i])
            } else {
                acc[i] + ca[i] * cb[i]
            };
        }
    }
    let tail: f32 = a_rest.iter().zip(b_rest).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel_l2(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b)
            .and_then(|d| d.sqr())
            .and_then(|d| d.sum_all())
            .and_then(|d| d.to_scalar::<f32>());
        let n = b
            .sqr()
            .and_then(|d| d.sum_all())
            .and_then(|d| d.to_scalar::<f32>());
        (d.expect("diff") / n.expect("norm")).sqrt()
    }

    #[test]
    fn gemv_matches_candle_matmul_for_every_shape_it_takes() -> Result<()> {
        let dev = Device::Cpu;
        // Odd sizes: remainders in the dot product and a partial last task.
        for (rows, k, n, bias) in [(1, 1029, 131, true), (3, 64, 200, false), (4, 7, 65, true)] {
            let w = Tensor::randn(0f32, 1.0, (n, k), &dev)?;
            let b = bias
                .then(|| Tensor::randn(0f32, 1.0, n, &dev))
                .transpose()?;
            let inner = candle_nn::Linear::new(w, b);
            let fast = Linear::new(inner.clone());
            assert_eq!(fast.gemv, gemv_enabled());
            let x = Tensor::randn(0f32, 1.0, (1, rows, k), &dev)?;
            let (got, want) = (fast.forward(&x)?, inner.forward(&x)?);
            assert_eq!(got.dims(), want.dims());
            let gap = rel_l2(&got, &want);
            assert!(gap < 1e-6, "rows {rows} k {k} n {n}: rel L2 {gap}");
        }
        Ok(())
    }

    #[test]
    fn every_dot_kernel_agrees_with_a_plain_sum() {
        let a: Vec<f32> = (0..1037)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0)
            .collect();
        let b: Vec<f32> = (0..1037)
            .map(|i| ((i * 53 % 97) as f32 - 48.0) / 31.0)
            .collect();
        let want: f64 = a.iter().zip(&b).map(|(x, y)| *x as f64 * *y as f64).sum();
        for (name, dot) in [
            ("portable", dot_portable as DotFn),
            ("detected", dot_kernel()),
        ] {
            let got = dot(&a, &b) as f64;
            assert!(
                (got - want).abs() < 1e-4 * want.abs().max(1.0),
                "{name}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn more_rows_and_non_f32_weights_keep_candles_matmul() -> Result<()> {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (8, 16), &dev)?;
        let fast = Linear::new(candle_nn::Linear::new(w.clone(), None));
        let x = Tensor::randn(0f32, 1.0, (1, GEMV_MAX_ROWS + 1, 16), &dev)?;
        let want = x.broadcast_matmul(&w.t()?)?;
        assert!(rel_l2(&fast.forward(&x)?, &want) < 1e-6);
        let half = Linear::new(candle_nn::Linear::new(w.to_dtype(DType::BF16)?, None));
        assert!(!half.gemv);
        Ok(())
    }
}
