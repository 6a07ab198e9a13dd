//! A linear layer whose f32 products on the CPU run on this project's kernels.
//!
//! Decoding multiplies one hidden row by every weight matrix of the decoder and by the LM head;
//! candle's CPU matmul reaches about 9.5 GB/s of weights for that shape where torch reaches ~25 GB/s
//! (SPEC §15). On AVX-512 up to [`GEMM_MAX_ROWS`] rows go through `model::gemm` (register-tiled
//! dot products, the weights streamed once, batch-invariant) and more through `model::packed_gemm`
//! (both operands packed, for a prefill and the towers); on other x86 CPUs up to [`GEMV_MAX_ROWS`]
//! rows take a GEMV of per-row dot products and more keep candle's matmul, as does every other
//! device. With `--quant` the decoder's layers hold GGML blocks instead
//! (`model::quant`).

use std::sync::Arc;

use candle_core::quantized::{QMatMul, QTensor};
use candle_core::{CpuStorage, CustomOp2, DType, Device, Layout, Module, Result, Shape, Tensor};
use rayon::prelude::*;

use super::gemm;
use super::packed_gemm;
use super::q4k::{self, Q4KRows, Q8KRows};
use super::q8::{self, Q8Rows};
use super::quant::Quant;

/// Up to this many input rows take the GEMV path (a batched decode step of the default
/// `--max-batch-size`); each weight row is read once for all of them.
pub const GEMV_MAX_ROWS: usize = 8;
/// Up to this many input rows take `model::gemm` on AVX-512 (a batched decode step, a short prefill
/// chunk); a longer prefill runs faster on `model::packed_gemm`.
pub const GEMM_MAX_ROWS: usize = 128;
/// Outputs per parallel task: a few hundred KB of weights, enough to amortise the scheduling.
const OUTPUTS_PER_TASK: usize = 64;

/// `y = x Wᵀ + b` with `W` `[out, in]`, as `candle_nn::Linear`.
#[derive(Debug, Clone)]
pub struct Linear {
    weights: Weights,
}

#[derive(Debug, Clone)]
enum Weights {
    Dense {
        inner: candle_nn::Linear,
        /// The weight qualifies for the GEMV path (CPU, f32, contiguous).
        gemv: bool,
    },
    /// GGML blocks (`--quant`).
    Quantized {
        weight: QuantWeight,
        bias: Option<Tensor>,
        quant: Quant,
    },
}

/// A quantized `[n, k]` weight.
#[derive(Debug, Clone)]
enum QuantWeight {
    /// On the CPU: the blocks row by row, multiplied here on rayon's threads with block dot
    /// products (`model::q8` for q8_0, `model::q4k` for q4k). candle's own `QMatMul` runs on a second, spinning
    /// thread pool that collapses when rayon's workers share the cores (EchoVLA-mini on this
    /// 2-core machine: 24 tokens/s through it, benches/RESULTS.md).
    Cpu {
        blocks: Arc<CpuBlocks>,
        n: usize,
        k: usize,
    },
    /// Elsewhere: candle's quantized matmul.
    Device(QMatMul),
}

#[derive(Debug)]
enum CpuBlocks {
    /// Our own q8_0 layout and kernels (`model::q8`: AVX-512BW).
    Q8_0(Q8Rows),
    /// Q4_K repacked for our kernels (`model::q4k`: AVX-512BW).
    Q4K(Q4KRows),
}

impl Linear {
    /// A layer of `weight [out, in]` and `bias [out]`.
    pub fn from_weight(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self::new(candle_nn::Linear::new(weight, bias))
    }

    pub fn new(inner: candle_nn::Linear) -> Self {
        let w = inner.weight();
        let gemv = matches!(w.device(), Device::Cpu)
            && w.dtype() == DType::F32
            && w.is_contiguous()
            && gemv_enabled();
        Self {
            weights: Weights::Dense { inner, gemv },
        }
    }

    /// The same layer with its weight in `quant` blocks; unchanged when the input width is not a
    /// multiple of the block size (or it is quantized already).
    pub fn quantized(self, quant: Quant) -> Result<Self> {
        let Weights::Dense { inner, .. } = &self.weights else {
            return Ok(self);
        };
        let weight = inner.weight();
        let (n, k) = weight.dims2()?;
        if !k.is_multiple_of(quant.block_size()) {
            return Ok(self);
        }
        let quantized = if weight.device().is_cpu() {
            let blocks = match quant {
                Quant::Q8_0 => CpuBlocks::Q8_0(quantize_weight_q8(weight)?),
                Quant::Q4K => CpuBlocks::Q4K(quantize_weight_q4k(weight)?),
            };
            QuantWeight::Cpu {
                blocks: Arc::new(blocks),
                n,
                k,
            }
        } else {
            QuantWeight::Device(QMatMul::from_qtensor(QTensor::quantize(
                weight,
                quant.ggml(),
            )?)?)
        };
        Ok(Self {
            weights: Weights::Quantized {
                weight: quantized,
                bias: inner.bias().cloned(),
                quant,
            },
        })
    }

    /// The weight's format when quantized.
    pub fn quant(&self) -> Option<Quant> {
        match &self.weights {
            Weights::Quantized { quant, .. } => Some(*quant),
            Weights::Dense { .. } => None,
        }
    }

    /// The float weight (`None` once quantized).
    pub fn weight(&self) -> Option<&Tensor> {
        match &self.weights {
            Weights::Dense { inner, .. } => Some(inner.weight()),
            Weights::Quantized { .. } => None,
        }
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (inner, gemv) = match &self.weights {
            Weights::Dense { inner, gemv } => (inner, *gemv),
            Weights::Quantized { weight, bias, .. } => {
                let y = weight.forward(&x.to_dtype(DType::F32)?)?;
                let y = match bias {
                    Some(b) => y.broadcast_add(&b.to_dtype(DType::F32)?)?,
                    None => y,
                };
                return y.to_dtype(x.dtype());
            }
        };
        let rows = x.elem_count() / x.dim(candle_core::D::Minus1)?.max(1);
        // On AVX-512 every row count takes our kernels (`product`); elsewhere only a few rows take
        // the GEMV.
        let ours = rows <= GEMV_MAX_ROWS || gemm::available();
        if !(gemv && x.dtype() == DType::F32 && ours) {
            return inner.forward(x);
        }
        let y = x.contiguous()?.apply_op2_no_bwd(inner.weight(), &Gemv)?;
        match inner.bias() {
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
        let (x, w) = (&x[x0..x1], &w[w0..w1]);
        let out = product(x, w, n, k);
        let mut dims = x_dims.to_vec();
        if let Some(last) = dims.last_mut() {
            *last = n;
        }
        Ok((CpuStorage::F32(out), Shape::from(dims)))
    }
}

/// Row-major `out[r·n + j] = Σ_i x[r·k + i] · w[j·k + i]`: up to [`GEMM_MAX_ROWS`] rows on
/// `model::gemm` (batch-invariant dot products, the weights unpacked), more on
/// `model::packed_gemm` (a prefill: packing pays there, benches/RESULTS.md), the GEMV without
/// AVX-512.
fn product(x: &[f32], w: &[f32], n: usize, k: usize) -> Vec<f32> {
    let rows = x.len() / k.max(1);
    let packed = if rows > GEMM_MAX_ROWS {
        packed_gemm::matmul_t(x, w, n, k)
    } else {
        None
    };
    packed
        .or_else(|| gemm::matmul_t(x, w, n, k))
        .unwrap_or_else(|| gemv(x, w, n, k))
}

/// Row-major `out[r·n + j] = Σ_i x[r·k + i] · w[j·k + i]`.
fn gemv(x: &[f32], w: &[f32], n: usize, k: usize) -> Vec<f32> {
    let rows = x.len() / k.max(1);
    let dot = dot_kernel();
    by_outputs(rows, n, |j, r| {
        dot(&w[j * k..(j + 1) * k], &x[r * k..(r + 1) * k])
    })
}

/// `out[r·n + j] = f(j, r)` for `rows` inputs and `n` outputs, the outputs split over rayon's
/// threads so that each weight row is read once for all inputs.
fn by_outputs(rows: usize, n: usize, f: impl Fn(usize, usize) -> f32 + Sync) -> Vec<f32> {
    by_output_tasks(rows, n, |first, out| {
        for (o, slots) in out.chunks_mut(rows.max(1)).enumerate() {
            for (r, slot) in slots.iter_mut().enumerate() {
                *slot = f(first + o, r);
            }
        }
    })
}

/// As [`by_outputs`], with `f(first, out)` filling a task's outputs `first..` for all `rows`
/// inputs at once: `out[o·rows + r]` is output `first + o` of input `r`.
fn by_output_tasks(rows: usize, n: usize, f: impl Fn(usize, &mut [f32]) + Sync) -> Vec<f32> {
    // Column-major while computing (outputs of one task contiguous), transposed at the end.
    let mut by_output = vec![0f32; n * rows];
    by_output
        .par_chunks_mut(OUTPUTS_PER_TASK * rows.max(1))
        .enumerate()
        .for_each(|(task, out)| f(task * OUTPUTS_PER_TASK, out));
    if rows <= 1 {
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

/// Calls `f` on the rows of a `[n, k]` weight in floats, a slab at a time: the float copy that a
/// conversion reads is never more than ~32 MB (an LM head of 151k × 2048 is 1.2 GB).
fn for_each_slab(weight: &Tensor, mut f: impl FnMut(&[f32])) -> Result<()> {
    let (n, k) = weight.dims2()?;
    let slab = ((32 << 20) / (4 * k.max(1))).max(1);
    for start in (0..n).step_by(slab) {
        let values = weight
            .narrow(0, start, slab.min(n - start))?
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        f(&values);
    }
    Ok(())
}

/// A `[n, k]` weight in Q4_K, repacked for our kernels.
fn quantize_weight_q4k(weight: &Tensor) -> Result<Q4KRows> {
    let mut rows = Q4KRows::with_width(weight.dim(1)?);
    for_each_slab(weight, |values| rows.push_rows(values))?;
    Ok(rows)
}

/// A `[n, k]` weight in our q8 layout.
fn quantize_weight_q8(weight: &Tensor) -> Result<Q8Rows> {
    let mut rows = Q8Rows::with_width(weight.dim(1)?);
    for_each_slab(weight, |values| rows.push_rows(values))?;
    Ok(rows)
}

/// `x [rows, k] · Wᵀ` for `W` in our q8 layout.
fn q8_matmul(x: &[f32], w: &Q8Rows, n: usize, k: usize) -> Vec<f32> {
    let dot = q8::rows_dot();
    grouped_matmul(
        x,
        n,
        k,
        q8::ROWS,
        Q8Rows::quantize,
        |first, group, out, stride| dot(w, first, group, out, stride),
    )
}

/// `x [rows, k] · Wᵀ` for `W` in Q4_K (the inputs in 8 bits, q8_K).
fn q4k_matmul(x: &[f32], w: &Q4KRows, n: usize, k: usize) -> Vec<f32> {
    let dot = q4k::rows_dot();
    grouped_matmul(
        x,
        n,
        k,
        q4k::ROWS,
        Q8KRows::quantize,
        |first, group, out, stride| dot(w, first, group, out, stride),
    )
}

/// A quantized product: the inputs quantized once, in groups of `group_rows`, and each task's
/// weight rows multiplied by every group (`dot(first, group, out, stride)` fills
/// `out[o·stride + r]`), so that a weight row is read once per group of inputs.
fn grouped_matmul<X: Sync>(
    x: &[f32],
    n: usize,
    k: usize,
    group_rows: usize,
    quantize: impl Fn(&[f32], usize) -> X,
    dot: impl Fn(usize, &X, &mut [f32], usize) + Sync,
) -> Vec<f32> {
    let groups: Vec<X> = x
        .chunks((group_rows * k).max(1))
        .map(|rows| quantize(rows, k))
        .collect();
    let rows = x.len() / k.max(1);
    by_output_tasks(rows, n, |first, out| {
        for (g, group) in groups.iter().enumerate() {
            dot(first, group, &mut out[g * group_rows..], rows);
        }
    })
}

impl QuantWeight {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (blocks, n, k) = match self {
            QuantWeight::Device(matmul) => return matmul.forward(&x.contiguous()?),
            QuantWeight::Cpu { blocks, n, k } => (blocks.as_ref(), *n, *k),
        };
        let dims = x.dims().to_vec();
        if dims.last() != Some(&k) {
            candle_core::bail!("quantized linear: input {dims:?} against weight [{n}, {k}]")
        }
        // Both formats multiply in 8 bits at any row count, a prefill too: their AVX-512 dot
        // products beat expanding the weight for candle's GEMM (3B-shaped 64-token prefill, q4k:
        // benches/RESULTS.md).
        let xs = x.flatten_all()?.to_vec1::<f32>()?;
        let out = match blocks {
            CpuBlocks::Q8_0(w) => q8_matmul(&xs, w, n, k),
            CpuBlocks::Q4K(w) => q4k_matmul(&xs, w, n, k),
        };
        let mut out_dims = dims;
        if let Some(last) = out_dims.last_mut() {
            *last = n;
        }
        Tensor::from_vec(out, out_dims, x.device())
    }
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

    fn uses_gemv(layer: &Linear) -> bool {
        matches!(layer.weights, Weights::Dense { gemv: true, .. })
    }

    fn rel_l2(a: &Tensor, b: &Tensor) -> f32 {
        crate::tensor_util::rel_l2(a, b).expect("rel L2") as f32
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
            assert_eq!(uses_gemv(&fast), gemv_enabled());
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
    fn quantized_layers_stay_close_to_the_float_product() -> Result<()> {
        let dev = Device::Cpu;
        // (in, out, rows): a multiple of both block sizes (a decode step, a batched one, a prefill
        // beyond GEMV_MAX_ROWS), a multiple of 32 only.
        for (k, n, rows) in [(512, 96, 1), (512, 96, 5), (512, 96, 12), (96, 40, 3)] {
            let w = Tensor::randn(0f32, 0.05, (n, k), &dev)?;
            let b = Tensor::randn(0f32, 0.1, n, &dev)?;
            let x = Tensor::randn(0f32, 1.0, (1, rows, k), &dev)?;
            let float = candle_nn::Linear::new(w, Some(b));
            let want = float.forward(&x)?;
            // Gaussian weights: ~1 % error at 8 bits, ~7 % at 4.5 (trained weights do better).
            for (quant, tol) in [(Quant::Q8_0, 0.015), (Quant::Q4K, 0.12)] {
                let layer = Linear::new(float.clone()).quantized(quant)?;
                if k % quant.block_size() != 0 {
                    assert_eq!(layer.quant(), None, "{quant} of width {k} stays f32");
                    assert!(layer.weight().is_some());
                    continue;
                }
                assert_eq!(layer.quant(), Some(quant));
                assert!(layer.weight().is_none());
                let got = layer.forward(&x)?;
                assert_eq!(got.dims(), want.dims());
                let err = rel_l2(&got, &want);
                assert!(err < tol, "{quant} {k}x{n}x{rows}: rel L2 {err}");
                // Not the float result by accident: the quantization is really there.
                assert!(err > 1e-5, "{quant} {k}x{n}x{rows}: rel L2 {err}");
            }
        }
        Ok(())
    }

    #[test]
    fn more_rows_match_candles_matmul_and_non_f32_weights_keep_it() -> Result<()> {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (8, 16), &dev)?;
        let fast = Linear::new(candle_nn::Linear::new(w.clone(), None));
        let x = Tensor::randn(0f32, 1.0, (1, GEMV_MAX_ROWS + 1, 16), &dev)?;
        let want = x.broadcast_matmul(&w.t()?)?;
        assert!(rel_l2(&fast.forward(&x)?, &want) < 1e-6);
        let half = Linear::new(candle_nn::Linear::new(w.to_dtype(DType::BF16)?, None));
        assert!(!uses_gemv(&half));
        Ok(())
    }
}
