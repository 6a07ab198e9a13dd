//! Deterministic random weights for any config, served through the `VarBuilder` interface: each tensor
//! is drawn from a generator seeded by (seed, tensor name), so a model is reproducible without files.
//! Used by the built-in demo model and by benchmarks on mid-size configs.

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
        let is_norm = name.contains("norm") || name.contains("ln_");
        if dims.len() == 1 && is_norm && name.ends_with("weight") {
            return Tensor::ones(dims, DType::F32, &Device::Cpu);
        }
        let std = if dims.len() == 1 {
            0.02
        } else if name.contains("embed_tokens") {
            1.0
        } else {
            let fan_in: usize = dims[1..].iter().product();
            1.0 / (fan_in.max(1) as f64).sqrt()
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
