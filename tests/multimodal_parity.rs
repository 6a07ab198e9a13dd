//! Issue 5 acceptance: transformers' multimodal fixtures through the whole pipeline — input_ids,
//! position_ids, rope_deltas identical; audio/image/video embeddings and prompt logits within rel L2
//! 1e-4; 32 greedy ids identical.

mod common;

use std::ops::ControlFlow;

use candle_core::{Device, Tensor};
use common::{fixture, reference, rel_l2, tiny_omni};
use echovla::dump::Dump;
use echovla::pipeline::request::{read_conversation_media, RequestOptions};
use echovla::pipeline::{GenerateOptions, Pipeline};
use echovla::prompt::conversation_file;
use echovla::weights::LoadOptions;

fn ints(t: &Tensor) -> Vec<i64> {
    t.flatten_all().unwrap().to_vec1::<i64>().unwrap()
}

fn run_case(p: &Pipeline, case: &str) {
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture(&format!("cases/{case}/case.json"))).unwrap(),
    )
    .unwrap();
    let msgs =
        conversation_file::load(&fixture(&format!("cases/{case}/conversation.json"))).unwrap();
    let conversation = read_conversation_media(msgs).unwrap();
    let video_size = &meta["processor_overrides"]["videos_kwargs"]["size"];
    let opts = RequestOptions {
        generate: GenerateOptions {
            max_new_tokens: 32,
            ignore_eos: true,
            ..Default::default()
        },
        video_min_pixels: video_size["shortest_edge"].as_u64().map(|v| v as usize),
        video_max_pixels: video_size["longest_edge"].as_u64().map(|v| v as usize),
        ..Default::default()
    };
    let mut dump = Dump::new();
    p.run(&conversation, &opts, Some(&mut dump), |_| {
        ControlFlow::Continue(())
    })
    .unwrap_or_else(|e| panic!("{case}: {e}"));
    let r = reference(&format!("cases/{case}/reference.safetensors"));
    for name in [
        "input_ids",
        "position_ids",
        "rope_deltas",
        "image_grid_thw",
        "video_grid_thw",
        "generated_ids",
    ] {
        if let Some(want) = r.get(name) {
            let got = dump
                .get(name)
                .unwrap_or_else(|| panic!("{case}: no {name} in the dump"));
            assert_eq!(ints(got), ints(want), "{case}: {name}");
        }
    }
    for name in ["audio_embeds", "image_embeds", "video_embeds", "logits"] {
        if let Some(want) = r.get(name) {
            let got = dump
                .get(name)
                .unwrap_or_else(|| panic!("{case}: no {name} in the dump"));
            let err = rel_l2(got, want).unwrap();
            eprintln!("{case}: {name} rel L2 {err:.2e}");
            assert!(err < 1e-4, "{case}: {name} rel L2 {err:e}");
        }
    }
}

#[test]
fn image_audio_text() {
    run_case(&tiny_omni(), "mm_image_audio_text");
}

#[test]
fn audio_image_text_other_order() {
    run_case(&tiny_omni(), "mm_audio_image_text");
}

#[test]
fn two_images_text() {
    run_case(&tiny_omni(), "mm_two_images_text");
}

#[test]
fn text_audio_only() {
    run_case(&tiny_omni(), "mm_text_audio");
}

#[test]
fn frames_audio() {
    run_case(&tiny_omni(), "mm_frames_audio");
}

#[test]
fn audio_in_video() {
    run_case(&tiny_omni(), "mm_audio_in_video");
}

/// A copy of a fixture model with the case's `config_overrides` ("section.field": value) applied
/// to its config.json.
fn model_with_overrides(case: &str) -> (tempfile::TempDir, Pipeline) {
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture(&format!("cases/{case}/case.json"))).unwrap(),
    )
    .unwrap();
    let src = fixture(&format!("models/{}", meta["model"].as_str().unwrap()));
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(&src).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
    }
    let cfg_path = dir.path().join("config.json");
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cfg_path).unwrap()).unwrap();
    for (key, value) in meta["config_overrides"].as_object().unwrap() {
        let (section, field) = key.split_once('.').unwrap();
        cfg[section][field] = value.clone();
    }
    std::fs::write(&cfg_path, serde_json::to_string(&cfg).unwrap()).unwrap();
    let p = Pipeline::load(
        dir.path().to_str().unwrap(),
        &Device::Cpu,
        &LoadOptions::default(),
    )
    .unwrap();
    (dir, p)
}

#[test]
fn mlp_activations_follow_hidden_act() {
    // gelu in the text MLP, tanh-gelu in the vision MLP (transformers' ACT2FN[hidden_act]).
    let (_dir, p) = model_with_overrides("mm_headdim_activations");
    run_case(&p, "mm_headdim_activations");
}
