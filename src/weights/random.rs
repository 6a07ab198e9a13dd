//! Deterministic random weights for any config, served through the `VarBuilder` interface: each tensor
//! is drawn from a generator seeded by (seed, tensor name), so a model is reproducible without files.
//! Used by the built-in demo model and by benchmarks on mid-size configs. [`DeviceRandomBackend`]
//! draws on the device itself (curand on CUDA) for models too large to draw on the host in time, as
//! the GPU check's 3B-shaped model: same distributions, not the same numbers.

use std::hash::{Hash, Hasher};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

/// Normal(0, 1/√fan_in) matrices, unit norm weights, small biases.
pub struct RandomBackend {
    seed: u64,
}

impl RandomBackend {
    pub fn var_builder(seed: u64, dtype: DType, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(Self { seed }), dtype, device.clone())
    }

    fn draw(&self, shape: &Shape, name: &str) -> candle_core::Result<Tensor> {
        let dims = shape.dims();
        let n = shape.elem_count();
        let Some(std) = init_std(dims, name) else {
            return Tensor::ones(dims, DType::F32, &Device::Cpu);
        };
        let mut hasher = std::collections::hash_map::DefaultHasher::new();
        (self.seed, name).hash(&mut hasher);
        let mut rng = rand::rngs::StdRng::seed_from_u64(hasher.finish());
        let normal =
            Normal::new(0.0f32, std as f32).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let values: Vec<f32> = (0..n).map(|_| normal.sample(&mut rng)).collect();
        Tensor::from_vec(values, dims, &Device::Cpu)
    }
}

/// The standard deviation a tensor is drawn with; `None` for norm weights (all ones).
fn init_std(dims: &[usize], name: &str) -> Option<f64> {
    let is_norm = name.contains("norm") || name.contains("ln_");
    if dims.len() == 1 && is_norm && name.ends_with("weight") {
        return None;
    }
    Some(if dims.len() == 1 {
        0.02
    } else if name.contains("embed_tokens") {
        1.0
    } else {
        let fan_in: usize = dims[1..].iter().product();
        1.0 / (fan_in.max(1) as f64).sqrt()
    })
}

impl SimpleBackend for RandomBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.draw(&s, name)?.to_dtype(dtype)?.to_device(dev)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("random weights need a shape for {name}")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// Random weights drawn where they live, with [`RandomBackend`]'s distributions: on CUDA by curand
/// (seeded once per builder), on the CPU by candle's thread RNG (not reproducible there).
pub struct DeviceRandomBackend;

impl DeviceRandomBackend {
    pub fn var_builder(
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> candle_core::Result<VarBuilder<'static>> {
        if device.is_cuda() {
            device.set_seed(seed)?;
        }
        Ok(VarBuilder::from_backend(
            Box::new(Self),
            dtype,
            device.clone(),
        ))
    }
}

impl SimpleBackend for DeviceRandomBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        match init_std(s.dims(), name) {
            None => Tensor::ones(s, dtype, dev),
            Some(std) => Tensor::randn(0f32, std as f32, s, dev)?.to_dtype(dtype),
        }
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("random weights need a shape for {name}")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_draws_have_the_host_draws_shape_dtype_and_scale() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let vb = DeviceRandomBackend::var_builder(1, DType::BF16, &dev)?;
        let w = vb.get((256, 512), "model.layers.0.mlp.up_proj.weight")?;
        assert_eq!((w.dims(), w.dtype()), (&[256, 512][..], DType::BF16));
        let std = w
            .to_dtype(DType::F32)?
            .sqr()?
            .mean_all()?
            .sqrt()?
            .to_scalar::<f32>()?;
        assert!(
            (std - 1.0 / 512f32.sqrt()).abs() < 0.01 * 1.0 / 512f32.sqrt() * 10.0,
            "{std}"
        );
        let norm = vb.get(64, "model.norm.weight")?;
        assert_eq!(norm.to_dtype(DType::F32)?.to_vec1::<f32>()?, vec![1.0; 64]);
        Ok(())
    }
}
