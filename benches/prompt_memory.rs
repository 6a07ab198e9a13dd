//! Peak memory of a prefill against the prompt's length: the decoder's attention is chunked (linear
//! memory), so peak RSS grows by the KV cache, the hidden states and a bounded transient per token —
//! not with the square of the prompt. For each model and length, the process's peak RSS (VmHWM,
//! reset through /proc/self/clear_refs) above the RSS before the prefill.
//!
//! `cargo bench --bench prompt_memory [-- mid|demo]`; results in `benches/RESULTS.md`.

use std::time::Instant;

use candle_core::Device;
use echovla::model::text::Positions3;
use echovla::pipeline::Pipeline;

#[path = "support/mid.rs"]
mod mid;
#[path = "support/rss.rs"]
mod rss;

/// `VmRSS` and `VmHWM` of this process, in bytes.
fn rss_and_peak() -> (u64, u64) {
    let status = |field| rss::status_bytes("/proc/self/status", field);
    (status("VmRSS:"), status("VmHWM:"))
}

fn reset_peak() {
    // "5" resets the peak resident set size to the current one (Linux ≥ 4.0).
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// Bytes of KV cache per prompt token: keys and values of every layer, f32.
fn kv_bytes_per_token(p: &Pipeline) -> u64 {
    let c = p.thinker.text.config();
    (2 * c.num_hidden_layers * c.num_key_value_heads * c.head_dim() * 4) as u64
}

fn measure(name: &str, p: &Pipeline, lengths: &[usize]) {
    let vocab = p.thinker.text.config().vocab_size as u32;
    let hidden = p.thinker.text.config().hidden_size as u64;
    let kv = kv_bytes_per_token(p);
    println!(
        "{name}: KV {kv} B/token, hidden states {} B/token (f32)",
        hidden * 4
    );
    println!("| prompt tokens | prefill s | peak above start (MB) | per 1k tokens (MB) | KV + hidden (MB) |");
    println!("|---|---|---|---|---|");
    for &l in lengths {
        // Ordinary text ids (below the special tokens at the top of a real vocabulary; the demo's
        // 256 byte tokens), deterministic.
        let ordinary = if vocab > 2000 {
            vocab - 1000
        } else {
            vocab.min(256)
        };
        let ids: Vec<u32> = (0..l as u32).map(|i| (i * 7919 + 13) % ordinary).collect();
        let embeds = match p.thinker.text.embed(&ids) {
            Ok(e) => e,
            Err(e) => return eprintln!("{name}: embedding failed: {e}"),
        };
        let mut cache = p.thinker.text.new_cache();
        reset_peak();
        let (start, _) = rss_and_peak();
        let t = Instant::now();
        let out = p
            .thinker
            .prefill(&embeds, &Positions3::text(0, l), &mut cache);
        let took = t.elapsed().as_secs_f64();
        let (_, peak) = rss_and_peak();
        if let Err(e) = out {
            return eprintln!("{name}: prefill of {l} tokens failed: {e}");
        }
        let above = peak.saturating_sub(start) as f64 / 1e6;
        println!(
            "| {l} | {took:.1} | {above:.0} | {:.0} | {:.0} |",
            above / (l as f64 / 1000.0),
            (kv + hidden * 4) as f64 * l as f64 / 1e6
        );
    }
}

fn main() {
    let which: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    let wants = |n: &str| which.is_empty() || which.iter().any(|w| w == n);
    if wants("demo") {
        match Pipeline::demo(&Device::Cpu) {
            Ok(p) => measure(
                "demo (2 layers, 4 heads / 2 kv, head_dim 16)",
                &p,
                &[4096, 16384, 32000],
            ),
            Err(e) => eprintln!("demo: {e}"),
        }
    }
    if wants("mid") {
        match mid::mid_pipeline() {
            Ok(p) => measure(
                "mid (12 layers, 16 heads / 4 kv, head_dim 64)",
                &p,
                &[1024, 2048, 4096],
            ),
            Err(e) => eprintln!("mid: {e}"),
        }
    }
}
