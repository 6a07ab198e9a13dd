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

/// The held-out EchoVLA-mini samples of `tests/fixtures/mini/samples.jsonl`.
pub fn mini_samples() -> Vec<serde_json::Value> {
    std::fs::read_to_string(fixture("mini/samples.jsonl"))
        .expect("tests/fixtures/mini/samples.jsonl")
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect()
}

/// The driving request of one [`mini_samples`] row: its camera frame, its speech, its ego state.
pub fn mini_request(sample: &serde_json::Value) -> echovla::pipeline::request::PlanRequest {
    use echovla::pipeline::request::{AudioInput, EncodedMedia, PlanInputs, PlanRequest};
    let file = |key: &str| {
        let name = sample[key].as_str().expect("a file name");
        EncodedMedia {
            bytes: std::fs::read(fixture(&format!("mini/{name}"))).expect("fixture file"),
            origin: name.into(),
        }
    };
    let ego = sample
        .get("ego")
        .filter(|e| !e.is_null())
        .map(|e| serde_json::from_value(e.clone()).expect("an ego state"));
    PlanRequest {
        image: Some(file("image")),
        audio: Some(AudioInput::Wav(file("audio"))),
        inputs: PlanInputs {
            ego,
            ..Default::default()
        },
        ..Default::default()
    }
}
