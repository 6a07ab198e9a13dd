//! The 3B-shaped decoder on the CPU (issue 12): Qwen2.5-Omni-3B's text config
//! (`models/qwen2.5-omni-3b/config.json`: 2048 wide, 36 layers, 151 936-token vocabulary, untied
//! head; the towers are left out, they run once per request) with random weights drawn at load, in
//! f32 or quantized as each layer is built (`--quant`). One format per process, so that the peak
//! RSS (`VmHWM`) is that format's:
//!
//!   cargo bench --bench decode_3b -- f32|q8_0|q4k [decode_steps]
//!
//! Prints one JSON line: weight bytes read per decode step, peak RSS, load time, a 64-token
//! prefill, decode tokens/s and the share of the memory-bandwidth floor it reaches (the floor
//! measured by copying a 1 GiB buffer in the same process). `scripts/bench-3b.sh` runs all three.

use std::time::Instant;

use candle_core::{DType, Device};
use echovla::config::ModelConfig;
use echovla::model::quant::Quant;
use echovla::model::text::{Positions3, TextModel};
use echovla::weights::random::RandomBackend;

#[path = "support/rss.rs"]
mod rss;

fn peak_rss() -> u64 {
    rss::status_bytes("/proc/self/status", "VmHWM:")
}

/// Read bandwidth, bytes/s: the best of three sums over a 1 GiB buffer, on all of rayon's
/// threads (as the decode step reads its weights).
fn read_bandwidth() -> f64 {
    use rayon::prelude::*;
    let buf = vec![1u64; 1 << 27];
    (0..3)
        .map(|_| {
            let t = Instant::now();
            let s: u64 = buf
                .par_chunks(1 << 16)
                .map(|c| c.iter().copied().fold(0u64, u64::wrapping_add))
                .reduce(|| 0, u64::wrapping_add);
            std::hint::black_box(s);
            (buf.len() * 8) as f64 / t.elapsed().as_secs_f64()
        })
        .fold(0.0, f64::max)
}

/// Bytes of the decoder's matrices and LM head per decode step in `quant` (bits per weight:
/// 32; 9 for q8_0 with its f32 scales, `model::q8`; 4.5 for q4k).
fn weight_bytes(model: &TextModel, quant: Option<Quant>) -> f64 {
    let c = model.config();
    let (h, i, hd) = (c.hidden_size, c.intermediate_size, c.head_dim());
    let (q, kv) = (c.num_attention_heads * hd, c.num_key_value_heads * hd);
    let per_layer = h * q + 2 * h * kv + q * h + 3 * h * i;
    let weights = (c.num_hidden_layers * per_layer + h * c.vocab_size) as f64;
    let bits = match quant {
        None => 32.0,
        Some(Quant::Q8_0) => 9.0,
        // GGML's 4.5, plus the scales and mins unpacked to a byte each (`model::q4k`).
        Some(Quant::Q4K) => 4.75,
    };
    weights * bits / 8.0
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let format = args.first().map(String::as_str).unwrap_or("q8_0");
    let quant = match format {
        "f32" => None,
        other => Some(other.parse::<Quant>().unwrap_or_else(|e| {
            eprintln!("decode_3b: {e}");
            std::process::exit(2)
        })),
    };
    let steps: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(16);
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = ModelConfig::from_file(&root.join("models/qwen2.5-omni-3b/config.json"))
        .unwrap_or_else(|e| {
            eprintln!("decode_3b: {e}");
            std::process::exit(1)
        });
    let dev = Device::Cpu;
    let t = Instant::now();
    let vb = RandomBackend::var_builder(7, DType::F32, &dev);
    let model = TextModel::with_quant(&config.thinker.text_config, vb.pp("thinker"), quant)
        .expect("the 3B-shaped decoder");
    let load_s = t.elapsed().as_secs_f64();
    let rss_after_load = peak_rss();

    let prompt: Vec<u32> = (0..64).map(|i| 1000 + i).collect();
    let mut cache = model.new_cache();
    let t = Instant::now();
    let h = model
        .forward(
            &model.embed(&prompt).expect("embed"),
            &Positions3::text(0, prompt.len()),
            &mut cache,
        )
        .expect("prefill");
    // As the pipeline does: the LM head over the last position only.
    let last = h.narrow(1, prompt.len() - 1, 1).expect("last position");
    model.logits(&last).expect("logits");
    let prefill_s = t.elapsed().as_secs_f64();

    let next = model.embed(&[4242]).expect("embed");
    let mut times = Vec::with_capacity(steps);
    for s in 0..steps {
        let t = Instant::now();
        let h = model
            .forward(
                &next,
                &Positions3::text((prompt.len() + s) as i64, 1),
                &mut cache,
            )
            .expect("step");
        model.logits(&h).expect("logits");
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    let bytes = weight_bytes(&model, quant);
    let bandwidth = read_bandwidth();
    let line = serde_json::json!({
        "format": format,
        "threads": rayon::current_num_threads(),
        "decoder_weight_bytes_per_step": bytes,
        "load_s": load_s,
        "peak_rss_after_load_bytes": rss_after_load,
        "peak_rss_bytes": peak_rss(),
        "prefill_64_tokens_s": prefill_s,
        "decode_steps": steps,
        "decode_step_median_s": median,
        "decode_tokens_per_s": 1.0 / median,
        "read_bandwidth_bytes_per_s": bandwidth,
        "share_of_bandwidth_floor": bytes / bandwidth / median,
    });
    println!("{line}");
}
