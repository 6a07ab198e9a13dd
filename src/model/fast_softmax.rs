//! An in-place softmax over the last dimension for f32 CPU tensors: the attention-score softmax of the
//! encoders, where candle's generic op (scalar libm `exp`, a fresh output buffer) costs more than the
//! two matmuls around it. `exp` is Cephes' `expf` (≈1 ulp, as torch's vectorised one), written
//! branch-free so it vectorises; other devices and dtypes use candle's op.

use candle_core::{CpuStorage, DType, Layout, Result, Tensor};
use rayon::prelude::*;

/// softmax(x) along the last dimension; consumes `x` and, on the CPU, overwrites its buffer, so no
/// other handle to that storage (a clone, a view) may be used afterwards.
pub fn softmax_last_dim(x: Tensor) -> Result<Tensor> {
    if supports_in_place(&x) {
        x.inplace_op1(&SoftmaxInPlace)?;
        Ok(x)
    } else {
        candle_nn::ops::softmax_last_dim(&x)
    }
}

/// Whether the in-place softmaxes run on `x` (a contiguous f32 CPU tensor).
pub fn supports_in_place(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32 && x.is_contiguous()
}

/// Causal softmax(x · scale) along the last dimension of attention scores, in place (see
/// [`supports_in_place`]; the scale is the product candle's `affine` would apply first): row r
/// (counted over all leading dimensions) is query `r % rows_per_group` of a chunk whose first query
/// sees `first_visible` keys; each query sees one more key than the one before. The visible keys get
/// the softmax, the rest exact zeros, as an additive −∞ mask would give, without building the mask.
pub fn causal_softmax_last_dim(
    x: Tensor,
    scale: f32,
    first_visible: usize,
    rows_per_group: usize,
) -> Result<Tensor> {
    x.inplace_op1(&CausalSoftmaxInPlace {
        scale,
        first_visible,
        rows_per_group: rows_per_group.max(1),
    })?;
    Ok(x)
}

struct SoftmaxInPlace;

impl candle_core::InplaceOp1 for SoftmaxInPlace {
    fn name(&self) -> &'static str {
        "softmax-last-dim-inplace"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> Result<()> {
        let (data, row) = rows_of(storage, layout, self.name())?;
        data.par_chunks_mut(row).for_each(softmax_row);
        Ok(())
    }
}

struct CausalSoftmaxInPlace {
    scale: f32,
    first_visible: usize,
    rows_per_group: usize,
}

impl candle_core::InplaceOp1 for CausalSoftmaxInPlace {
    fn name(&self) -> &'static str {
        "causal-softmax-last-dim-inplace"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> Result<()> {
        let (data, row) = rows_of(storage, layout, self.name())?;
        causal_softmax_rows(
            data,
            row,
            self.scale,
            self.first_visible,
            self.rows_per_group,
        );
        Ok(())
    }
}

/// [`causal_softmax_last_dim`] on raw scores: rows of `keys` values, in place.
pub fn causal_softmax_rows(
    scores: &mut [f32],
    keys: usize,
    scale: f32,
    first_visible: usize,
    rows_per_group: usize,
) {
    let rows_per_group = rows_per_group.max(1);
    scores
        .par_chunks_mut(keys.max(1))
        .enumerate()
        .for_each(|(r, values)| {
            let visible = (first_visible + r % rows_per_group).min(values.len());
            let (seen, hidden) = values.split_at_mut(visible);
            if scale != 1.0 {
                seen.iter_mut().for_each(|x| *x *= scale);
            }
            softmax_row(seen);
            hidden.fill(0.0);
        });
}

/// The contiguous f32 data of a tensor and its row length (the last dimension).
fn rows_of<'a>(
    storage: &'a mut CpuStorage,
    layout: &Layout,
    op: &str,
) -> Result<(&'a mut [f32], usize)> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: f32 only")
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle_core::bail!("{op}: contiguous input only")
    };
    let row = layout.dims().last().copied().unwrap_or(1).max(1);
    Ok((&mut data[start..end], row))
}

fn softmax_row(row: &mut [f32]) {
    if row.is_empty() {
        return;
    }
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut lanes = [0f32; 8];
    let mut chunks = row.chunks_exact_mut(8);
    for chunk in &mut chunks {
        for (x, acc) in chunk.iter_mut().zip(lanes.iter_mut()) {
            *x = exp(*x - max);
            *acc += *x;
        }
    }
    for x in chunks.into_remainder() {
        *x = exp(*x - max);
        lanes[0] += *x;
    }
    let inv = 1.0 / lanes.iter().sum::<f32>();
    for x in row.iter_mut() {
        *x *= inv;
    }
}

/// Cephes `expf`: n = round(x·log2 e) by the 1.5·2²³ trick, r = x − n·ln 2 in two parts, a degree-5
/// polynomial, then scale by 2ⁿ through the exponent bits. Inputs are clamped to the finite range.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const SHIFTER: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let t = x * std::f32::consts::LOG2_E + SHIFTER;
    let n = t - SHIFTER;
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = p * r * r + r + 1.0;
    let scale = ((t.to_bits() as i32 - 0x4B40_0000 + 127) << 23) as u32;
    y * f32::from_bits(scale)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn exp_is_within_two_ulp_of_libm() {
        for i in 0..400_000 {
            let x = -87.0 + i as f32 * 0.000_4;
            let (a, b) = (exp(x), x.exp());
            assert!(((a - b) / b).abs() < 2.5e-7, "x={x}: {a} vs {b}");
        }
    }

    #[test]
    fn causal_equals_a_masked_softmax() {
        // Two groups of three queries after 4 cached keys: query i sees 5 + i keys.
        let (rows, keys) = (3, 7);
        let x = Tensor::randn(0f32, 3.0, (2, rows, keys), &Device::Cpu).unwrap();
        let mask: Vec<f32> = (0..2 * rows)
            .flat_map(|r| {
                (0..keys).map(move |j| {
                    if j < 5 + r % rows {
                        0.0
                    } else {
                        f32::NEG_INFINITY
                    }
                })
            })
            .collect();
        let mask = Tensor::from_vec(mask, (2, rows, keys), &Device::Cpu).unwrap();
        let scaled = (&x * 0.125).unwrap();
        let expected = candle_nn::ops::softmax_last_dim(&(&scaled + mask).unwrap()).unwrap();
        let got = causal_softmax_last_dim(x.copy().unwrap(), 0.125, 5, rows).unwrap();
        let err = crate::tensor_util::rel_l2(&got, &expected).unwrap();
        assert!(err < 1e-6, "{err}");
        let got: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(got[5..7], [0.0, 0.0], "hidden keys are exact zeros");
    }

    #[test]
    fn matches_candle_softmax() {
        let x = Tensor::randn(0f32, 4.0, (3, 5, 37), &Device::Cpu).unwrap();
        let expected = candle_nn::ops::softmax_last_dim(&x).unwrap();
        let got = softmax_last_dim(x.copy().unwrap()).unwrap();
        let err = crate::tensor_util::rel_l2(&got, &expected).unwrap();
        assert!(err < 1e-6, "{err}");
        let sums = got
            .sum(2)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5));
    }
}
