//! The transformers fixtures on the device: every `text*`/`mm*` case of `tests/fixtures/cases` run
//! end to end (`Pipeline::generate_text` / `Pipeline::run` with a dump, as `tests/text_parity.rs`
//! and `tests/multimodal_parity.rs` do on the CPU) in f32 and in bf16.
//!
//! Bars:
//! - f32: ids identical, logits and embeddings rel L2 ≤ 1e-4, the 32 greedy ids identical;
//! - bf16, with weights rounded to bf16 beforehand (HF-style init, as
//!   `text_parity::bf16_close_to_f32`): the prompt logits within rel L2 1e-2 of the same weights in
//!   f32 on the device, and ≥ 90 % of 32 greedy ids the same — the computation's own error.
//! - bf16 on the fixtures themselves is reported, not barred: their weights are re-drawn to amplify
//!   errors (transformers' own bf16 run of text_omni is 2.38e-2 from its f32 logits, and the CPU's
//!   bf16 runs of the cases are 1.5e-2 … 7.8e-2 with 0 … 100 % greedy agreement), so there each case
//!   shows its distance to the reference and, off the CPU, to the same bf16 run on the CPU.

use std::collections::HashMap;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use echovla::dump::Dump;
use echovla::model::text::Positions3;
use echovla::pipeline::request::{read_conversation_media, RequestOptions};
use echovla::pipeline::{GenerateOptions, Pipeline};
use echovla::prompt::conversation::{Message, Part};
use echovla::prompt::conversation_file;
use echovla::tensor_util::rel_l2;
use echovla::weights::LoadOptions;
use serde_json::{json, Value};

const F32_BAR: f64 = 1e-4;
const BF16_BAR: f64 = 1e-2;
/// transformers' own bf16 logits vs its f32 ones on the amplified text_omni fixture (a yardstick).
const TRANSFORMERS_BF16_TEXT_OMNI: f64 = 2.38e-2;
const GREEDY_TOKENS: usize = 32;
const AGREEMENT_BAR: f64 = 0.9;

type Result<T> = std::result::Result<T, String>;

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

pub fn run(root: &Path, device: &Device) -> Value {
    let fixtures = root.join("tests/fixtures");
    let cases = match list_cases(&fixtures) {
        Ok(c) => c,
        Err(e) => return json!({"ok": false, "error": e}),
    };
    let mut results = Vec::new();
    let (mut f32_ok, mut bf16_ok) = (true, true);
    let (mut agree, mut compared) = (0usize, 0usize);
    for case in &cases {
        for dtype in [DType::F32, DType::BF16] {
            let t = Instant::now();
            let mut r = match run_case(&fixtures, case, device, dtype) {
                Ok(r) => r,
                Err(e) => json!({"error": e, "ok": false}),
            };
            r["case"] = json!(case.name);
            r["dtype"] = json!(format!("{dtype:?}").to_lowercase());
            r["seconds"] = json!(t.elapsed().as_secs_f64());
            let ok = r["ok"].as_bool().unwrap_or(false);
            if dtype == DType::F32 {
                f32_ok &= ok;
            } else {
                bf16_ok &= ok;
                agree += r["greedy_same"].as_u64().unwrap_or(0) as usize;
                compared += r["greedy_compared"].as_u64().unwrap_or(0) as usize;
            }
            eprintln!("parity {}", r);
            results.push(r);
        }
    }
    let agreement = if compared > 0 {
        agree as f64 / compared as f64
    } else {
        0.0
    };
    let hf_init = match bf16_hf_init(&fixtures, device) {
        Ok(v) => v,
        Err(e) => json!({"error": e, "ok": false}),
    };
    let hf_ok = hf_init["ok"].as_bool().unwrap_or(false);
    json!({
        "ok": f32_ok && hf_ok,
        "f32_ok": f32_ok,
        "bf16_ok": hf_ok,
        "bf16_hf_init": hf_init,
        "bf16_fixtures": {
            "all_ok": bf16_ok,
            "greedy_agreement_with_reference": agreement,
            "note": "amplified fixture weights: reported, not barred (see examples/gpu_check/parity.rs)",
            "transformers_bf16_text_omni_rel_l2": TRANSFORMERS_BF16_TEXT_OMNI,
        },
        "bars": {
            "f32_rel_l2": F32_BAR, "bf16_rel_l2": BF16_BAR, "bf16_greedy_agreement": AGREEMENT_BAR,
        },
        "cases": results,
    })
}

struct Case {
    name: String,
    dir: PathBuf,
    meta: Value,
}

/// The text and multimodal cases that run on a fixture model as it is (no config overrides).
fn list_cases(fixtures: &Path) -> Result<Vec<Case>> {
    let mut cases = Vec::new();
    let dir = fixtures.join("cases");
    for entry in std::fs::read_dir(&dir).map_err(|e| format!("{}: {e}", dir.display()))? {
        let dir = entry.map_err(err)?.path();
        let Ok(text) = std::fs::read_to_string(dir.join("case.json")) else {
            continue;
        };
        let meta: Value = serde_json::from_str(&text).map_err(err)?;
        let kind = meta["kind"].as_str().unwrap_or("");
        let runnable = matches!(kind, "text" | "text_lora" | "mm")
            && meta.get("config_overrides").is_none()
            && dir.join("reference.safetensors").is_file();
        if runnable {
            let name = dir
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            cases.push(Case { name, dir, meta });
        }
    }
    cases.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(cases)
}

fn load(fixtures: &Path, case: &Case, device: &Device, dtype: DType) -> Result<Pipeline> {
    let model = case.meta["model"].as_str().unwrap_or("tiny-omni");
    let lora = case.meta["adapter"]
        .as_str()
        .map(|a| case.dir.join(a))
        .filter(|_| case.meta["kind"] == "text_lora");
    let opts = LoadOptions {
        dtype: Some(dtype),
        lora,
        progress: false,
        quant: None,
    };
    let dir = fixtures.join("models").join(model);
    Pipeline::load(&dir.to_string_lossy(), device, &opts).map_err(err)
}

/// One case at one dtype; with `cpu_dump` on a GPU for bf16, the same run on the CPU too.
fn run_case(fixtures: &Path, case: &Case, device: &Device, dtype: DType) -> Result<Value> {
    let p = load(fixtures, case, device, dtype)?;
    let dump = dump_case(&p, case)?;
    let reference =
        candle_core::safetensors::load(case.dir.join("reference.safetensors"), &Device::Cpu)
            .map_err(err)?;
    let mut out = compare(&dump, &reference, dtype)?;
    if dtype == DType::BF16 && !device.is_cpu() {
        let cpu = dump_case(&load(fixtures, case, &Device::Cpu, dtype)?, case)?;
        if let (Some(a), Some(b)) = (dump.get("logits"), cpu.get("logits")) {
            out["logits_rel_l2_vs_cpu_bf16"] = json!(rel_l2(a, b).map_err(err)?);
        }
        if let (Some(a), Some(b)) = (dump.get("generated_ids"), cpu.get("generated_ids")) {
            let (same, n) = agreement(a, b)?;
            out["greedy_agreement_vs_cpu_bf16"] = json!(same as f64 / n.max(1) as f64);
        }
    }
    Ok(out)
}

fn dump_case(p: &Pipeline, case: &Case) -> Result<Dump> {
    let conversation = case.dir.join("conversation.json");
    let msgs = conversation_file::load(&conversation).map_err(err)?;
    let generate = GenerateOptions {
        max_new_tokens: case.meta["flags"]["max_new_tokens"].as_u64().unwrap_or(32) as usize,
        ignore_eos: true,
        ..Default::default()
    };
    let mut dump = Dump::new();
    if case.meta["kind"] == "mm" {
        let conversation = read_conversation_media(msgs).map_err(err)?;
        let video_size = &case.meta["processor_overrides"]["videos_kwargs"]["size"];
        let opts = RequestOptions {
            generate,
            video_min_pixels: video_size["shortest_edge"].as_u64().map(|v| v as usize),
            video_max_pixels: video_size["longest_edge"].as_u64().map(|v| v as usize),
            ..Default::default()
        };
        p.run(&conversation, &opts, Some(&mut dump), |_| {
            ControlFlow::Continue(())
        })
        .map_err(err)?;
    } else {
        let mut messages = Vec::new();
        for m in msgs {
            let mut parts = Vec::new();
            for part in m.parts {
                match part {
                    Part::Text(t) => parts.push(Part::Text(t)),
                    other => return Err(format!("text case with a media part {:?}", other.kind())),
                }
            }
            messages.push(Message {
                role: m.role,
                parts,
            });
        }
        let ids = p.text_prompt_ids(&messages).map_err(err)?;
        p.generate_text(&ids, &generate, Some(&mut dump), |_| {
            ControlFlow::Continue(())
        })
        .map_err(err)?;
    }
    Ok(dump)
}

fn ints(t: &Tensor) -> Result<Vec<i64>> {
    t.flatten_all()
        .and_then(|t| t.to_dtype(DType::I64))
        .and_then(|t| t.to_vec1::<i64>())
        .map_err(err)
}

/// Positions of `got` equal to `want` (over the shorter length), and that length.
fn agreement(got: &Tensor, want: &Tensor) -> Result<(usize, usize)> {
    let (g, w) = (ints(got)?, ints(want)?);
    let n = g.len().min(w.len());
    Ok((g.iter().zip(&w).filter(|(a, b)| a == b).count(), n))
}

fn compare(dump: &Dump, reference: &HashMap<String, Tensor>, dtype: DType) -> Result<Value> {
    let mut out = json!({});
    let mut ok = true;
    for name in [
        "input_ids",
        "position_ids",
        "rope_deltas",
        "image_grid_thw",
        "video_grid_thw",
    ] {
        if let Some(want) = reference.get(name) {
            let same = dump.get(name).map(ints).transpose()? == Some(ints(want)?);
            out[format!("{name}_identical")] = json!(same);
            ok &= same;
        }
    }
    let bar = if dtype == DType::F32 {
        F32_BAR
    } else {
        TRANSFORMERS_BF16_TEXT_OMNI
    };
    for name in ["audio_embeds", "image_embeds", "video_embeds", "logits"] {
        if let Some(want) = reference.get(name) {
            let got = dump
                .get(name)
                .ok_or_else(|| format!("no {name} in the dump"))?;
            let e = rel_l2(got, want).map_err(err)?;
            out[format!("{name}_rel_l2")] = json!(e);
            ok &= e <= bar;
        }
    }
    if let (Some(got), Some(want)) = (dump.get("generated_ids"), reference.get("generated_ids")) {
        let (same, n) = agreement(got, want)?;
        out["greedy_same"] = json!(same);
        out["greedy_compared"] = json!(n);
        if dtype == DType::F32 {
            ok &= same == n;
        }
    }
    out["bar"] = json!(bar);
    out["ok"] = json!(ok);
    Ok(out)
}

/// bf16 vs f32 on the device with bf16-representable weights (deterministic pseudo-normal, std
/// 0.02, norms one), as `tests/text_parity.rs::bf16_close_to_f32` on the CPU.
fn bf16_hf_init(fixtures: &Path, device: &Device) -> Result<Value> {
    let model = fixtures.join("models/tiny-omni");
    let reference = candle_core::safetensors::load(
        fixtures.join("cases/text_omni/reference.safetensors"),
        &Device::Cpu,
    )
    .map_err(err)?;
    let ids: Vec<u32> = ints(reference.get("input_ids").ok_or("no input_ids")?)?
        .into_iter()
        .map(|i| i as u32)
        .collect();
    let (t32, t16) = (
        hf_init_thinker(&model, device, DType::F32)?,
        hf_init_thinker(&model, device, DType::BF16)?,
    );
    let (l32, g32) = prompt_logits_and_greedy(&t32, &ids)?;
    let (l16, g16) = prompt_logits_and_greedy(&t16, &ids)?;
    let e = rel_l2(&l16, &l32).map_err(err)?;
    let same = g32.iter().zip(&g16).filter(|(a, b)| a == b).count();
    let agreement = same as f64 / GREEDY_TOKENS as f64;
    Ok(json!({
        "logits_rel_l2_bf16_vs_f32": e,
        "greedy_agreement_bf16_vs_f32": agreement,
        "greedy_f32": g32, "greedy_bf16": g16,
        "ok": e > 0.0 && e <= BF16_BAR && agreement >= AGREEMENT_BAR,
    }))
}

fn hf_init_thinker(
    model: &Path,
    device: &Device,
    dtype: DType,
) -> Result<echovla::model::thinker::Thinker> {
    let cfg = echovla::config::ModelConfig::from_file(&model.join("config.json")).map_err(err)?;
    let shards = echovla::weights::Shards::open(model).map_err(err)?;
    let mut tensors = HashMap::new();
    let mut seed = 0u64;
    for (name, info) in shards.infos() {
        let Some(rel) = name.strip_prefix("thinker.") else {
            continue;
        };
        seed += 1;
        let t = if rel.ends_with("norm.weight") || rel.ends_with("ln_q.weight") {
            Tensor::ones(info.shape.as_slice(), DType::F32, &Device::Cpu).map_err(err)?
        } else {
            let n: usize = info.shape.iter().product();
            let h = |k: u64| {
                ((k.wrapping_mul(0x9E3779B97F4A7C15) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
            };
            let v: Vec<f32> = (0..n)
                .map(|i| {
                    let k = seed * 1_000_003 + 2 * i as u64;
                    let (u1, u2) = (h(k), h(k + 1));
                    (0.02 * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
                })
                .collect();
            Tensor::from_vec(v, info.shape.as_slice(), &Device::Cpu).map_err(err)?
        };
        tensors.insert(rel.to_string(), t.to_dtype(DType::BF16).map_err(err)?);
    }
    let vb = candle_nn::VarBuilder::from_tensors(tensors, dtype, device);
    echovla::model::thinker::Thinker::new(&cfg.thinker, vb).map_err(err)
}

/// The prompt's logits (on the CPU) and the greedy continuation of `GREEDY_TOKENS` ids.
fn prompt_logits_and_greedy(
    thinker: &echovla::model::thinker::Thinker,
    ids: &[u32],
) -> Result<(Tensor, Vec<u32>)> {
    use echovla::generate::Decoder;
    let embeds = thinker.text.embed(ids).map_err(err)?;
    let mut cache = thinker.text.new_cache();
    let hidden = thinker
        .prefill(&embeds, &Positions3::text(0, ids.len()), &mut cache)
        .map_err(err)?;
    let logits = thinker
        .text
        .logits(&hidden)
        .and_then(|l| l.to_device(&Device::Cpu))
        .map_err(err)?;
    let mut token =
        echovla::generate::sampling::argmax(&thinker.last_logits(&hidden).map_err(err)?);
    let mut greedy = vec![token];
    let mut decoder = thinker.decoder(&mut cache, 0);
    while greedy.len() < GREEDY_TOKENS {
        token = decoder.step_greedy(token).map_err(err)?;
        greedy.push(token);
    }
    Ok((logits, greedy))
}
