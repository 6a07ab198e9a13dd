//! Speed on a real-sized model: the Qwen2.5-Omni-3B config with random weights drawn on the device
//! (`Pipeline::with_device_random_weights`), at the device's default dtype (bf16 on CUDA).
//!
//! - `load_s`: building the thinker (draws and conversions on the device, synchronised);
//! - `ttft`: `models/examples/front_camera.jpg` (1600×900, default max_pixels) + 5 s of speech (the
//!   example command looped) + the driving prompt, through `Pipeline::run`: median of 3 after a
//!   warm-up (the warm-up pays the PTX JIT and cuBLAS start-up, reported apart);
//! - `decode_b1`: tokens/s of one sequence after a short text prompt and after the multimodal one;
//! - `decode_b8`: tokens/s of `batch` sequences stepped together (`Pipeline::decode_step`, the
//!   engine's continuous-batching step);
//! - `copy_bandwidth`: a device-to-device copy of 1 GiB (read + write bytes / time, best of 5);
//! - `roofline`: decoder weight bytes read per step (+ the f32 KV cache at that context) ÷ that
//!   bandwidth gives the ideal step time; the ratio is measured / ideal tokens per second.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use echovla::audio::mel::{FeatureExtractorConfig, LogMelSpectrogram};
use echovla::audio::wav::{read_wav_file, AudioClip, AudioLimits};
use echovla::config::{ModelConfig, TextConfig};
use echovla::pipeline::request::{
    AudioInput, Conversation, EncodedMedia, MediaInput, RequestOptions,
};
use echovla::pipeline::{GenerateOptions, Pipeline, Processors};
use echovla::prompt::conversation::{Message, Part};
use echovla::prompt::tokenizer::Tokenizer;
use echovla::vision::{ImageProcessor, VideoProcessor};
use serde_json::{json, Value};

type Result<T> = std::result::Result<T, String>;

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

const SPEECH_S: f64 = 5.0;

pub fn run(
    root: &Path,
    device: &Device,
    config: Option<&str>,
    decode_tokens: usize,
    batch: usize,
) -> Value {
    let mut out = json!({});
    if let Err(e) = measure(root, device, config, decode_tokens, batch, &mut out) {
        eprintln!("speed: {e}");
        out["error"] = json!(e);
    }
    out
}

fn measure(
    root: &Path,
    device: &Device,
    config: Option<&str>,
    decode_tokens: usize,
    batch: usize,
    out: &mut Value,
) -> Result<()> {
    let config_path = match config {
        Some(c) => PathBuf::from(c),
        None => root.join("models/qwen2.5-omni-3b/config.json"),
    };
    let config_path = if config_path.is_dir() {
        config_path.join("config.json")
    } else {
        config_path
    };
    let config = ModelConfig::from_file(&config_path).map_err(err)?;
    let dtype = echovla::weights::default_dtype(device);
    out["config"] = json!(config_path.display().to_string());
    out["dtype"] = json!(format!("{dtype:?}").to_lowercase());
    out["attention"] = json!(
        "matmul + candle's fused softmax kernel: candle 0.11 has no fused CUDA attention \
         (candle_nn::ops::sdpa is Metal-only; flash-attn is the separate candle-flash-attn crate)"
    );

    out["copy_bandwidth"] = copy_bandwidth(device)?;
    let bandwidth = out["copy_bandwidth"]["bytes_per_s"].as_f64().unwrap_or(0.0);

    let t = Instant::now();
    let p = pipeline(root, &config_path, &config, device, dtype)?;
    out["load_s"] = json!(t.elapsed().as_secs_f64());
    if let Some((free, total)) = echovla::device::memory_info(device) {
        out["memory_after_load"] = json!({"free_bytes": free, "total_bytes": total});
    }
    let weights = decoder_weight_bytes(&config.thinker.text_config, dtype);
    out["decoder_weight_bytes_per_step"] = json!(weights);
    let kv_per_token = p.kv_bytes_per_token() as f64;
    eprintln!("speed: loaded in {:.1} s", out["load_s"]);

    // TTFT: image + speech + the driving prompt.
    let conversation = driving_conversation(root)?;
    let opts = |max_new_tokens: usize| RequestOptions {
        generate: GenerateOptions {
            max_new_tokens,
            ignore_eos: true,
            ..Default::default()
        },
        constrain_cot: Some(false),
        ..Default::default()
    };
    let warm = p
        .run(&conversation, &opts(1), None, |_| ControlFlow::Continue(()))
        .map_err(err)?;
    let mut ttfts = Vec::new();
    let mut last = warm.clone();
    for _ in 0..3 {
        last = p
            .run(&conversation, &opts(1), None, |_| ControlFlow::Continue(()))
            .map_err(err)?;
        ttfts.push(last.timings.ttft_ms);
    }
    ttfts.sort_by(f64::total_cmp);
    out["ttft"] = json!({
        "median_ms": ttfts[ttfts.len() / 2],
        "runs_ms": ttfts,
        "warmup_ms": warm.timings.ttft_ms,
        "prompt_tokens": last.usage.prompt_tokens,
        "last_run_timings": last.timings,
        "note": "stage timings are host-side; GPU work is asynchronous, so only ttft and total are synchronised figures",
    });
    eprintln!("speed: ttft {:.0} ms", ttfts[ttfts.len() / 2]);

    // Batch 1: after a short text prompt and after the multimodal prompt.
    let text_prompt = text_ids(
        &p,
        "Describe the road ahead and what the driver should do next.",
    )?;
    let gen = GenerateOptions {
        max_new_tokens: decode_tokens,
        ignore_eos: true,
        ..Default::default()
    };
    let short = p
        .generate_text(&text_prompt, &gen, None, |_| ControlFlow::Continue(()))
        .map_err(err)?;
    let mm = p
        .run(&conversation, &opts(decode_tokens), None, |_| {
            ControlFlow::Continue(())
        })
        .map_err(err)?;
    let roofline = |tok_s: f64, rows: usize, context: usize| -> Value {
        let bytes = weights as f64 + rows as f64 * context as f64 * kv_per_token;
        let ideal = if bytes > 0.0 {
            rows as f64 * bandwidth / bytes
        } else {
            0.0
        };
        json!({
            "bytes_per_step": bytes, "ideal_tokens_per_s": ideal,
            "ratio": if ideal > 0.0 { tok_s / ideal } else { 0.0 },
        })
    };
    let ctx_short = text_prompt.len() + decode_tokens / 2;
    let ctx_mm = mm.usage.prompt_tokens + decode_tokens / 2;
    out["decode_b1"] = json!({
        "short_prompt": {
            "prompt_tokens": text_prompt.len(), "tokens": short.usage.completion_tokens,
            "tokens_per_s": short.timings.decode_tokens_per_s,
            "roofline": roofline(short.timings.decode_tokens_per_s, 1, ctx_short),
        },
        "multimodal_prompt": {
            "prompt_tokens": mm.usage.prompt_tokens, "tokens": mm.usage.completion_tokens,
            "tokens_per_s": mm.timings.decode_tokens_per_s,
            "roofline": roofline(mm.timings.decode_tokens_per_s, 1, ctx_mm),
        },
    });
    eprintln!(
        "speed: decode b1 {:.1} tok/s",
        short.timings.decode_tokens_per_s
    );

    if batch > 1 {
        let (tok_s, steps) = batched_decode(&p, batch, decode_tokens)?;
        out["decode_batched"] = json!({
            "batch": batch, "steps": steps, "tokens_per_s": tok_s,
            "per_sequence_tokens_per_s": tok_s / batch as f64,
            "roofline": roofline(tok_s, batch, ctx_short),
        });
        eprintln!("speed: decode b{batch} {tok_s:.1} tok/s");
    }
    Ok(())
}

/// The pipeline: the config's thinker on device-drawn weights, the tokenizer of the config's folder
/// when it has one (else Qwen2's real one from the fixtures), default processors.
fn pipeline(
    root: &Path,
    config_path: &Path,
    config: &ModelConfig,
    device: &Device,
    dtype: DType,
) -> Result<Pipeline> {
    let dir = config_path.parent().unwrap_or(Path::new("."));
    let tok_dir = if dir.join("tokenizer.json").is_file() {
        dir.to_path_buf()
    } else {
        root.join("tests/fixtures/tokenizers/qwen2-real")
    };
    let tokenizer = Tokenizer::from_model_dir(&tok_dir, Some(&config.thinker)).map_err(err)?;
    let processors = if dir.join("preprocessor_config.json").is_file() {
        Processors::from_model_dir(dir).map_err(err)?
    } else {
        Processors {
            mel: LogMelSpectrogram::new(FeatureExtractorConfig::omni()),
            image: ImageProcessor::from_config(&json!({}), "gpu_check").map_err(err)?,
            video: VideoProcessor::from_config(&json!({}), "gpu_check").map_err(err)?,
        }
    };
    Pipeline::with_device_random_weights(
        "gpu-check-random",
        config,
        tokenizer,
        processors,
        17,
        device,
        dtype,
    )
    .map_err(err)
}

/// The user turn of a driving request: camera image, 5 s of speech, the instruction.
fn driving_conversation(root: &Path) -> Result<Conversation> {
    let image = root.join("models/examples/front_camera.jpg");
    let bytes = std::fs::read(&image).map_err(|e| format!("{}: {e}", image.display()))?;
    let wav = root.join("models/examples/turn_left_speed_up.wav");
    let clip = read_wav_file(&wav, &AudioLimits::default()).map_err(err)?;
    let n = (SPEECH_S * clip.sample_rate_hz as f64) as usize;
    let samples: Vec<f32> = clip.samples.iter().copied().cycle().take(n).collect();
    let speech = AudioClip {
        samples,
        sample_rate_hz: clip.sample_rate_hz,
    };
    Ok(vec![Message {
        role: "user".into(),
        parts: vec![
            Part::Image(MediaInput::Image(EncodedMedia {
                bytes,
                origin: image.display().to_string(),
            })),
            Part::Audio(MediaInput::Audio(AudioInput::Samples(speech))),
            Part::Text(echovla::pipeline::DRIVING_USER_PROMPT.to_string()),
        ],
    }])
}

fn text_ids(p: &Pipeline, text: &str) -> Result<Vec<u32>> {
    let messages = vec![Message {
        role: "user".to_string(),
        parts: vec![Part::Text(text.to_string())],
    }];
    p.text_prompt_ids(&messages).map_err(err)
}

/// `batch` copies of the prompt, prefilled, then stepped together; tokens/s over the timed steps
/// (the first step, which samples from the prefill logits, is left out).
fn batched_decode(p: &Pipeline, batch: usize, steps: usize) -> Result<(f64, usize)> {
    let conversation: Conversation = vec![Message {
        role: "user".to_string(),
        parts: vec![Part::Text(
            "Describe the road ahead and what the driver should do next.".to_string(),
        )],
    }];
    let options = RequestOptions {
        generate: GenerateOptions {
            max_new_tokens: steps + 2,
            ignore_eos: true,
            ..Default::default()
        },
        constrain_cot: Some(false),
        ..Default::default()
    };
    let request = p
        .preprocessor
        .prepare_chat(&conversation, options, None)
        .map_err(err)?;
    let mut seqs = Vec::with_capacity(batch);
    for _ in 0..batch {
        let mut s = p.start_sequence(&request).map_err(err)?;
        while let Some(false) = p
            .step(&mut [], Some(&mut s), 0)
            .map_err(err)?
            .prefill_done
            .transpose()
            .map_err(err)?
        {}
        seqs.push(s);
    }
    let mut refs: Vec<&mut echovla::pipeline::Sequence> = seqs.iter_mut().collect();
    p.step(&mut refs, None, 0).map_err(err)?;
    echovla::device::synchronize(&p.device).map_err(err)?;
    let t = Instant::now();
    for _ in 0..steps {
        for r in p.step(&mut refs, None, 0).map_err(err)?.tokens {
            r.map_err(err)?;
        }
    }
    echovla::device::synchronize(&p.device).map_err(err)?;
    let s = t.elapsed().as_secs_f64();
    Ok(((batch * steps) as f64 / s, steps))
}

/// Weight bytes one decode step reads: every decoder matrix and bias, the final norm, the LM head
/// (the embedding table is only indexed, unless tied to the head).
fn decoder_weight_bytes(c: &TextConfig, dtype: DType) -> u64 {
    let (h, i, d) = (c.hidden_size, c.intermediate_size, c.head_dim());
    let (q, kv) = (c.num_attention_heads * d, c.num_key_value_heads * d);
    let attn = h * q + q + 2 * (h * kv + kv) + q * h;
    let mlp = 3 * h * i;
    let per_layer = attn + mlp + 2 * h;
    let params = c.num_hidden_layers * per_layer + h + c.vocab_size * h;
    (params * dtype.size_in_bytes()) as u64
}

/// Device-to-device copy bandwidth: 1 GiB on a GPU (64 MiB on the CPU), best of 5 after a warm-up.
fn copy_bandwidth(device: &Device) -> Result<Value> {
    let bytes: usize = if device.is_cpu() { 64 << 20 } else { 1 << 30 };
    let src = Tensor::zeros(bytes / 4, DType::F32, device).map_err(err)?;
    let mut best = f64::INFINITY;
    for round in 0..6 {
        echovla::device::synchronize(device).map_err(err)?;
        let t = Instant::now();
        let dst = src.copy().map_err(err)?;
        echovla::device::synchronize(device).map_err(err)?;
        let s = t.elapsed().as_secs_f64();
        drop(dst);
        if round > 0 {
            best = best.min(s);
        }
    }
    let rate = 2.0 * bytes as f64 / best;
    Ok(json!({
        "buffer_bytes": bytes, "best_s": best, "bytes_per_s": rate,
        "gb_per_s": rate / 1e9, "counts": "read + write bytes",
    }))
}
