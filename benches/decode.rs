//! Decode-time CPU kernels: the GEMV of `model::linear` against candle's matmul for the decoder's
//! and the LM head's shapes, and one decode step of a mid-size random decoder (1024 wide, 12 layers,
//! Qwen2's 151 936-token vocabulary) after a 256-token prompt, in f32 and with `--quant q8_0` /
//! `q4k` (each quantized model's logits error against f32 is printed). `ECHOVLA_GEMV=0` turns the
//! GEMV off for the f32 decode step, for an A/B run of the same binary.

use candle_core::{DType, Device, Module, Tensor};
use criterion::{criterion_group, criterion_main, Criterion};
use echovla::config::ModelConfig;
use echovla::model::linear::Linear;
use echovla::model::quant::Quant;
use echovla::model::text::{Positions3, TextModel};
use echovla::weights::random::RandomBackend;

fn gemv(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("gemv_1_row");
    group.sample_size(10);
    // (in, out): mid-size q/o and MLP, 3B MLP, the LM head of a 1024-wide model.
    for (k, n) in [(1024, 2816), (2816, 1024), (2048, 11008), (1024, 151_936)] {
        let w = Tensor::randn(0f32, 0.02, (n, k), &dev).expect("weights");
        let x = Tensor::randn(0f32, 1.0, (1, 1, k), &dev).expect("input");
        let candle = candle_nn::Linear::new(w, None);
        let ours = Linear::new(candle.clone());
        group.bench_function(format!("candle matmul {k}x{n}"), |b| {
            b.iter(|| candle.forward(&x).expect("matmul"))
        });
        group.bench_function(format!("gemv {k}x{n}"), |b| {
            b.iter(|| ours.forward(&x).expect("gemv"))
        });
    }
    group.finish();
}

/// `model::gemm` (every f32 product on AVX-512) at the row counts of a decode step, a batched step
/// of eight and a prefill chunk, against candle's matmul; GFLOP/s = 2·rows·k·n / time.
fn gemm_rows(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("gemm_rows");
    group.sample_size(10);
    let only: Option<usize> = std::env::var("GEMM_ROWS").ok().and_then(|v| v.parse().ok());
    for (k, n) in [(1024, 2816), (2816, 1024), (1024, 151_936)] {
        let w = Tensor::randn(0f32, 0.02, (n, k), &dev).expect("weights");
        let candle = candle_nn::Linear::new(w, None);
        let ours = Linear::new(candle.clone());
        for rows in [1usize, 8, 64, 128, 472] {
            if only.is_some_and(|o| o != rows) || (n > 100_000 && rows > 8) {
                continue;
            }
            let x = Tensor::randn(0f32, 1.0, (1, rows, k), &dev).expect("input");
            group.bench_function(format!("ours {rows}x{k}x{n}"), |b| {
                b.iter(|| ours.forward(&x).expect("gemm"))
            });
            if rows > 8 {
                group.bench_function(format!("candle {rows}x{k}x{n}"), |b| {
                    b.iter(|| candle.forward(&x).expect("matmul"))
                });
            }
        }
    }
    group.finish();
}

/// The `--quant` products (`model::q8`, `model::q4k`) at the row counts of a decode step, a batched
/// step of eight and a prefill chunk, for the mid decoder's shapes and its LM head; `QUANT_ROWS=N`
/// and `DECODE_QUANT=q8_0|q4k` pick one.
fn quant_rows(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("quant_rows");
    group.sample_size(10);
    let only_rows: Option<usize> = std::env::var("QUANT_ROWS")
        .ok()
        .and_then(|v| v.parse().ok());
    let only_quant = std::env::var("DECODE_QUANT").ok();
    for quant in [Quant::Q8_0, Quant::Q4K] {
        if only_quant.as_deref().is_some_and(|o| o != quant.name()) {
            continue;
        }
        for (k, n) in [(1024, 2816), (2816, 1024), (1024, 151_936)] {
            let w = Tensor::randn(0f32, 0.02, (n, k), &dev).expect("weights");
            let layer = Linear::new(candle_nn::Linear::new(w, None))
                .quantized(quant)
                .expect("quantize");
            for rows in [1usize, 8, 64] {
                if only_rows.is_some_and(|o| o != rows) || (n > 100_000 && rows > 8) {
                    continue;
                }
                let x = Tensor::randn(0f32, 1.0, (1, rows, k), &dev).expect("input");
                group.bench_function(format!("{} {rows}x{k}x{n}", quant.name()), |b| {
                    b.iter(|| layer.forward(&x).expect("product"))
                });
            }
        }
    }
    group.finish();
}

fn decode_step(c: &mut Criterion) {
    // As `echovla`'s main does (before the first parallel loop starts rayon's threads).
    echovla::threads::init();
    echovla::malloc::init();
    let dev = Device::Cpu;
    let config = ModelConfig::from_json_str(
        r#"{"model_type": "qwen2_5_omni_thinker", "text_config": {
            "vocab_size": 151936, "hidden_size": 1024, "intermediate_size": 2816,
            "num_hidden_layers": 12, "num_attention_heads": 16, "num_key_value_heads": 4,
            "rope_parameters": {"rope_type": "default", "rope_theta": 1000000.0, "mrope_section": [8, 12, 12]}}}"#,
        "decode bench config",
    )
    .expect("config");
    let gemv = std::env::var("ECHOVLA_GEMV").map_or(true, |v| v != "0");
    let prompt: Vec<u32> = (0..256).map(|i| 1000 + i).collect();
    let mut group = c.benchmark_group("decode_step_mid_1024x12_vocab151936");
    group.sample_size(10);
    let mut float_logits: Option<Tensor> = None;
    // f32, then `--quant q8_0` and `q4k` (the same random weights, quantized as they are built).
    // `DECODE_QUANT=f32|q8_0|q4k` builds only that model (for a profile of one).
    let only = std::env::var("DECODE_QUANT").ok();
    for quant in [None, Some(Quant::Q8_0), Some(Quant::Q4K)] {
        if only
            .as_deref()
            .is_some_and(|o| o != quant.map_or("f32", Quant::name))
        {
            continue;
        }
        let vb = RandomBackend::var_builder(7, DType::F32, &dev);
        let model = TextModel::with_quant(&config.thinker.text_config, vb.pp("thinker"), quant)
            .expect("model");
        let mut cache = model.new_cache();
        let embeds = model.embed(&prompt).expect("embed");
        model
            .forward(&embeds, &Positions3::text(0, prompt.len()), &mut cache)
            .expect("prefill");
        let next = model.embed(&[4242]).expect("embed");
        // On the compute pool, as the server and the CLI run it (`threads::on_pool`).
        let step = |cache: &mut echovla::model::kv_cache::KvCache| {
            echovla::threads::on_pool(|| {
                let h = model
                    .forward(&next, &Positions3::text(256, 1), cache)
                    .expect("step");
                cache.truncate(256);
                model.logits(&h).expect("logits")
            })
        };
        // The logits' error against f32 for the same prompt (random weights: a property of the
        // format, not of a trained model's margins — tests/quant.rs has those).
        let logits = step(&mut cache).flatten_all().expect("flat");
        match &float_logits {
            None => float_logits = Some(logits),
            Some(want) => {
                let err = echovla::tensor_util::rel_l2(&logits, want).expect("rel L2");
                let same_argmax = logits.argmax(0).and_then(|a| a.to_scalar::<u32>()).ok()
                    == want.argmax(0).and_then(|a| a.to_scalar::<u32>()).ok();
                eprintln!(
                    "{}: logits rel L2 vs f32 {:.2e}, same argmax {same_argmax}",
                    quant.map_or("f32", Quant::name),
                    err
                );
            }
        }
        let name = match quant {
            Some(q) => q.name(),
            None if gemv => "f32 gemv",
            None => "f32 candle matmul",
        };
        group.bench_function(name, |b| b.iter(|| step(&mut cache)));
        // A batched step of 8 sequences (the engine's default batch), each after its own prompt.
        if quant.is_none() || std::env::var("DECODE_BATCH_ALL").is_ok() {
            let mut caches: Vec<_> = (0..8).map(|_| cache.clone()).collect();
            let next8 = model.embed(&[4242; 8]).expect("embed");
            let positions = Positions3 {
                t: vec![256; 8],
                h: vec![256; 8],
                w: vec![256; 8],
            };
            group.bench_function(format!("{name} batch of 8"), |b| {
                b.iter(|| {
                    echovla::threads::on_pool(|| {
                        let mut refs: Vec<_> = caches.iter_mut().collect();
                        let h = model
                            .forward_segments(&next8, &positions, &mut refs, &[1; 8])
                            .expect("batched step");
                        for c in caches.iter_mut() {
                            c.truncate(256);
                        }
                        model.logits(&h).expect("logits")
                    })
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, gemv, gemm_rows, quant_rows, decode_step);
criterion_main!(benches);
