//! Issue 2 acceptance: text-only prompts through the chat template match transformers on the tiny
//! fixtures — input_ids identical, prompt logits within rel L2 1e-4 (f32), 32 greedy tokens identical,
//! explicit 3-D positions, bf16 vs f32, and a merged PEFT LoRA adapter.

mod common;

use std::ops::ControlFlow;

use candle_core::{DType, Device, Tensor};
use common::{fixture, reference, rel_l2};
use echovla::dump::Dump;
use echovla::model::text::Positions3;
use echovla::pipeline::{GenerateOptions, Pipeline};
use echovla::prompt::conversation::{Message, Part};
use echovla::prompt::conversation_file;
use echovla::weights::LoadOptions;

fn case_json(case: &str) -> serde_json::Value {
    let path = fixture(&format!("cases/{case}/case.json"));
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn load(model: &str, opts: LoadOptions) -> Pipeline {
    Pipeline::load(
        fixture(&format!("models/{model}")).to_str().unwrap(),
        &Device::Cpu,
        &opts,
    )
    .unwrap_or_else(|e| panic!("loading {model}: {e}"))
}

fn text_messages(case: &str) -> Vec<Message> {
    let msgs =
        conversation_file::load(&fixture(&format!("cases/{case}/conversation.json"))).unwrap();
    msgs.into_iter()
        .map(|m| Message {
            role: m.role,
            parts: m
                .parts
                .into_iter()
                .map(|p| match p {
                    Part::Text(t) => Part::Text(t),
                    other => panic!("text case has a media part: {other:?}"),
                })
                .collect(),
        })
        .collect()
}

fn ids_of(t: &Tensor) -> Vec<i64> {
    t.flatten_all().unwrap().to_vec1::<i64>().unwrap()
}

/// Runs a text case; returns the dump.
fn run_case(p: &Pipeline, case: &str) -> Dump {
    let cfg = case_json(case);
    let ids = p.text_prompt_ids(&text_messages(case)).unwrap();
    let max_new = cfg["flags"]["max_new_tokens"].as_u64().unwrap_or(32) as usize;
    let opts = GenerateOptions {
        max_new_tokens: max_new,
        ignore_eos: true,
        ..Default::default()
    };
    let mut dump = Dump::new();
    p.generate_text(&ids, &opts, Some(&mut dump), |_| ControlFlow::Continue(()))
        .unwrap();
    dump
}

fn check_against_reference(case: &str, model: &str, opts: LoadOptions) {
    let p = load(model, opts);
    let dump = run_case(&p, case);
    let r = reference(&format!("cases/{case}/reference.safetensors"));
    for name in ["input_ids", "position_ids", "rope_deltas", "generated_ids"] {
        let Some(want) = r.get(name) else { continue };
        assert_eq!(
            ids_of(dump.get(name).unwrap()),
            ids_of(want),
            "{case}: {name} differs"
        );
    }
    let err = rel_l2(dump.get("logits").unwrap(), &r["logits"]).unwrap();
    assert!(err < 1e-4, "{case}: logits rel L2 {err:e}");
}

#[test]
fn text_omni_default_system_prompt() {
    check_against_reference("text_omni", "tiny-omni", LoadOptions::default());
}

#[test]
fn text_omni_custom_system_prompt() {
    check_against_reference("text_omni_system", "tiny-omni", LoadOptions::default());
}

#[test]
fn text_thinker_only_checkpoint() {
    let model = case_json("text_thinker")["model"]
        .as_str()
        .unwrap()
        .to_string();
    check_against_reference("text_thinker", &model, LoadOptions::default());
}

#[test]
fn explicit_text_head_dim() {
    // text_config.head_dim 24 with hidden 32 and 2 heads: q/o are 48 wide, rope over 24.
    check_against_reference("text_headdim", "tiny-headdim", LoadOptions::default());
}

#[test]
fn lora_adapter_matches_peft_merge() {
    for adapter in ["adapter", "adapter_v4_names"] {
        let opts = LoadOptions {
            lora: Some(fixture(&format!("cases/text_lora/{adapter}"))),
            ..Default::default()
        };
        check_against_reference("text_lora", "tiny-omni", opts);
    }
}

#[test]
fn explicit_3d_positions() {
    for case in ["text_omni_pos3d", "text_thinker_pos3d"] {
        let model = case_json(case)["model"].as_str().unwrap().to_string();
        let p = load(&model, LoadOptions::default());
        let r = reference(&format!("cases/{case}/reference.safetensors"));
        let ids: Vec<u32> = p.text_prompt_ids(&text_messages(case)).unwrap();
        assert_eq!(
            ids.iter().map(|&i| i as i64).collect::<Vec<_>>(),
            ids_of(&r["input_ids"])
        );
        let pos = ids_of(&r["position_ids"]);
        let l = ids.len();
        let positions = Positions3 {
            t: pos[..l].to_vec(),
            h: pos[l..2 * l].to_vec(),
            w: pos[2 * l..].to_vec(),
        };
        assert_ne!(
            positions,
            Positions3::text(0, l),
            "{case}: positions are trivial"
        );
        let embeds = p.thinker.text.embed(&ids).unwrap();
        let mut cache = p.thinker.text.new_cache();
        let hidden = p.thinker.prefill(&embeds, &positions, &mut cache).unwrap();
        let logits = p.thinker.text.logits(&hidden).unwrap().squeeze(0).unwrap();
        let err = rel_l2(&logits, &r["logits"]).unwrap();
        assert!(err < 1e-4, "{case}: logits rel L2 {err:e}");
    }
}

/// HF-style initialisation (normal std 0.02, unit norms) of tiny-omni's thinker: the conditioning of a
/// real checkpoint, unlike the fixture's deliberately amplified weights.
fn hf_init_thinker(dtype: DType) -> echovla::model::thinker::Thinker {
    let cfg =
        echovla::config::ModelConfig::from_file(&fixture("models/tiny-omni/config.json")).unwrap();
    let shards = echovla::weights::Shards::open(&fixture("models/tiny-omni")).unwrap();
    let mut tensors = std::collections::HashMap::new();
    let mut seed = 0u64;
    for (name, info) in shards.infos() {
        let Some(rel) = name.strip_prefix("thinker.") else {
            continue;
        };
        seed += 1;
        let t = if rel.ends_with("norm.weight") || rel.ends_with("ln_q.weight") {
            Tensor::ones(info.shape.as_slice(), DType::F32, &Device::Cpu).unwrap()
        } else {
            let n: usize = info.shape.iter().product();
            let v: Vec<f32> = (0..n)
                .map(|i| {
                    // deterministic pseudo-normal via Box-Muller on a hash
                    let h = |k: u64| {
                        ((k.wrapping_mul(0x9E3779B97F4A7C15) >> 11) as f64 + 0.5)
                            / (1u64 << 53) as f64
                    };
                    let (u1, u2) = (
                        h(seed * 1_000_003 + 2 * i as u64),
                        h(seed * 1_000_003 + 2 * i as u64 + 1),
                    );
                    (0.02 * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
                })
                .collect();
            Tensor::from_vec(v, info.shape.as_slice(), &Device::Cpu).unwrap()
        };
        tensors.insert(rel.to_string(), t.to_dtype(DType::BF16).unwrap());
    }
    let vb = candle_nn::VarBuilder::from_tensors(tensors, dtype, &Device::Cpu);
    echovla::model::thinker::Thinker::new(&cfg.thinker, vb).unwrap()
}

fn prompt_logits(thinker: &echovla::model::thinker::Thinker, ids: &[u32]) -> Tensor {
    let embeds = thinker.text.embed(ids).unwrap();
    let mut cache = thinker.text.new_cache();
    let hidden = thinker
        .prefill(&embeds, &Positions3::text(0, ids.len()), &mut cache)
        .unwrap();
    thinker.text.logits(&hidden).unwrap()
}

#[test]
fn bf16_close_to_f32() {
    let ids: Vec<u32> = ids_of(&reference("cases/text_omni/reference.safetensors")["input_ids"])
        .into_iter()
        .map(|i| i as u32)
        .collect();
    // bf16-representable weights, so the difference is the computation's.
    let l32 = prompt_logits(&hf_init_thinker(DType::F32), &ids);
    let l16 = prompt_logits(&hf_init_thinker(DType::BF16), &ids);
    let err = rel_l2(&l16, &l32).unwrap();
    eprintln!("bf16 vs f32 logits, HF-style init: rel L2 {err:.3e}");
    assert!(err < 1e-2, "bf16 logits rel L2 {err:e}");
    assert!(err > 0.0, "bf16 run identical to f32: dtype not applied");

    // The fixture's weights are re-drawn to amplify errors: there transformers' own bf16 run is
    // 2.38e-2 from its f32 one (rounding the weights alone: 1.32e-2). Do at least as well end to end.
    let f32_dump = run_case(&load("tiny-omni", LoadOptions::default()), "text_omni");
    let bf16 = load(
        "tiny-omni",
        LoadOptions {
            dtype: Some(DType::BF16),
            ..Default::default()
        },
    );
    assert_eq!(bf16.dtype, DType::BF16);
    let bf16_dump = run_case(&bf16, "text_omni");
    let err = rel_l2(
        bf16_dump.get("logits").unwrap(),
        f32_dump.get("logits").unwrap(),
    )
    .unwrap();
    eprintln!("bf16 vs f32 logits on the amplified fixture: rel L2 {err:.3e}");
    assert!(
        err < 2.38e-2,
        "bf16 logits rel L2 {err:e} worse than transformers' bf16"
    );
}
