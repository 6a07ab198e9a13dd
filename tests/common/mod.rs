//! Shared helpers for integration tests: fixture paths and reference tensors.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{Device, Tensor};

#[allow(unused_imports)]
pub use echovla::tensor_util::rel_l2;

/// `tests/fixtures/<rel>`.
pub fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

/// The tiny full-Omni fixture checkpoint, loaded in f32 on the CPU.
pub fn tiny_omni() -> echovla::pipeline::Pipeline {
    echovla::pipeline::Pipeline::load(
        fixture("models/tiny-omni").to_str().expect("a UTF-8 path"),
        &Device::Cpu,
        &echovla::weights::LoadOptions::default(),
    )
    .expect("the tiny-omni fixture loads")
}

/// Loads a reference safetensors file written by the fixture generator.
pub fn reference(rel: &str) -> HashMap<String, Tensor> {
    let path = fixture(rel);
    candle_core::safetensors::load(&path, &Device::Cpu)
        .unwrap_or_else(|e| panic!("cannot load reference {}: {e}", path.display()))
}
