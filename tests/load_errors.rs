//! Issue 2: loading errors name the culprit (file and tensor).

mod common;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use common::fixture;
use echovla::pipeline::Pipeline;
use echovla::weights::LoadOptions;

/// A writable copy of tiny-thinker (single model.safetensors) with its tensors editable.
fn copy_thinker(edit: impl FnOnce(&mut HashMap<String, Tensor>)) -> tempfile::TempDir {
    let src = fixture("models/tiny-thinker");
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(&src).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
    }
    let mut tensors =
        candle_core::safetensors::load(src.join("model.safetensors"), &Device::Cpu).unwrap();
    edit(&mut tensors);
    candle_core::safetensors::save(&tensors, dir.path().join("model.safetensors")).unwrap();
    dir
}

fn load_err(dir: &Path) -> String {
    match Pipeline::load(dir.to_str().unwrap(), &Device::Cpu, &LoadOptions::default()) {
        Ok(_) => panic!("loading {} should fail", dir.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn missing_model_dir() {
    let msg = load_err(Path::new("/nonexistent/model-dir"));
    assert!(msg.contains("/nonexistent/model-dir"), "{msg}");
}

#[test]
fn missing_config() {
    let dir = copy_thinker(|_| {});
    std::fs::remove_file(dir.path().join("config.json")).unwrap();
    let msg = load_err(dir.path());
    assert!(msg.contains("config.json"), "{msg}");
}

#[test]
fn missing_weights_file_and_shard() {
    let dir = copy_thinker(|_| {});
    std::fs::remove_file(dir.path().join("model.safetensors")).unwrap();
    let msg = load_err(dir.path());
    assert!(msg.contains("model.safetensors"), "{msg}");

    // A sharded checkpoint whose index names a shard that is not there.
    let src = fixture("models/tiny-omni");
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(&src).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
    }
    std::fs::remove_file(dir.path().join("model-00002-of-00003.safetensors")).unwrap();
    let msg = load_err(dir.path());
    assert!(msg.contains("model-00002-of-00003.safetensors"), "{msg}");
}

#[test]
fn missing_tensor() {
    let dir = copy_thinker(|t| {
        t.remove("model.layers.1.mlp.up_proj.weight");
    });
    let msg = load_err(dir.path());
    assert!(msg.contains("model.layers.1.mlp.up_proj.weight"), "{msg}");
    assert!(msg.contains("model.safetensors"), "{msg}");
}

#[test]
fn shape_mismatch() {
    let dir = copy_thinker(|t| {
        let w = t["model.layers.0.self_attn.q_proj.weight"].clone();
        let (o, i) = w.dims2().unwrap();
        t.insert(
            "model.layers.0.self_attn.q_proj.weight".into(),
            Tensor::zeros((o, i + 1), DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let msg = load_err(dir.path());
    assert!(
        msg.contains("model.layers.0.self_attn.q_proj.weight") && msg.contains("shape"),
        "{msg}"
    );
    assert!(msg.contains("model.safetensors"), "{msg}");
}

#[test]
fn dtype_mismatch() {
    let dir = copy_thinker(|t| {
        let w = &t["model.norm.weight"];
        let ints = Tensor::zeros(w.shape(), DType::I64, &Device::Cpu).unwrap();
        t.insert("model.norm.weight".into(), ints);
    });
    let msg = load_err(dir.path());
    assert!(
        msg.contains("model.norm.weight") && msg.contains("dtype"),
        "{msg}"
    );
}

#[test]
fn unknown_model_type() {
    let dir = copy_thinker(|_| {});
    let path = dir.path().join("config.json");
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, text.replacen("qwen2_5_omni_thinker", "llama", 1)).unwrap();
    let msg = load_err(dir.path());
    assert!(
        msg.contains("llama") && msg.contains("config.json"),
        "{msg}"
    );
}

#[test]
fn corrupt_safetensors() {
    let dir = copy_thinker(|_| {});
    std::fs::write(
        dir.path().join("model.safetensors"),
        b"not safetensors at all",
    )
    .unwrap();
    let msg = load_err(dir.path());
    assert!(msg.contains("model.safetensors"), "{msg}");
}

/// Issue 13: `Pipeline::load` turned `Thinker::new`'s error into a string (`PipelineError::Weights`),
/// dropping its source; it is `PipelineError::Model` now, with the `ThinkerError` as its source.
#[test]
fn a_model_build_error_keeps_its_source() {
    use echovla::model::thinker::ThinkerError;
    use echovla::pipeline::PipelineError;
    let dir = copy_thinker(|t| {
        let w = t["model.layers.0.mlp.down_proj.weight"].clone();
        let (o, i) = w.dims2().unwrap();
        t.insert(
            "model.layers.0.mlp.down_proj.weight".into(),
            Tensor::zeros((o + 1, i), DType::F32, &Device::Cpu).unwrap(),
        );
    });
    match Pipeline::load(
        dir.path().to_str().unwrap(),
        &Device::Cpu,
        &LoadOptions::default(),
    ) {
        Err(e @ PipelineError::Model(_)) => {
            let source = std::error::Error::source(&e).expect("the model error is the source");
            assert!(source.downcast_ref::<ThinkerError>().is_some(), "{source}");
            assert!(e.to_string().contains("down_proj"), "{e}");
        }
        Err(other) => panic!("a model build error, not {other:?}"),
        Ok(_) => panic!("a wrong shape must fail the load"),
    }
}
