//! The GPU check of issue 17 (`scripts/gpu-check.sh` runs it): one command on a GPU host, no network,
//! writes one JSON report —
//!
//! 1. `host`: `nvidia-smi`, `ldconfig -p`, and which CUDA libraries the process actually loaded;
//! 2. `parity`: the transformers fixtures (`tests/fixtures/cases`) on the device in f32 (logits rel L2
//!    ≤ 1e-4, greedy ids identical) and bf16 (see `parity.rs` for its bars);
//! 3. `speed`: the 3B-shaped model (`models/qwen2.5-omni-3b/config.json`, random weights drawn on
//!    the device): load time, TTFT for the front-camera JPEG + 5 s of speech, decode tokens/s at
//!    batch 1 and 8, the device's copy bandwidth and the roofline ratio.
//!
//! `--device cpu` runs the same code on the CPU (the speed part on a small config) so the report's
//! logic is tested where no GPU is.

mod host;
mod parity;
mod speed;

use std::path::PathBuf;
use std::time::Instant;

use clap::Parser;
use serde_json::{json, Value};

#[derive(Debug, Parser)]
#[command(about = "echovla GPU check: parity on the fixtures and speed on the 3B-shaped model")]
struct Args {
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cuda")]
    device: String,
    /// Where the JSON report goes.
    #[arg(long, default_value = "gpu-check.json")]
    out: PathBuf,
    /// The repository root (fixtures, models/).
    #[arg(long, default_value = ".")]
    root: PathBuf,
    /// Model config of the speed part; the 3B config by default, `mid` for a 12-layer model.
    #[arg(long)]
    speed_config: Option<String>,
    /// Tokens generated per decode measurement.
    #[arg(long, default_value_t = 64)]
    decode_tokens: usize,
    /// Sequences of the batched decode measurement.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Only these parts (host, parity, speed); all by default.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
}

fn main() {
    let args = Args::parse();
    let started = Instant::now();
    let mut report = json!({
        "tool": "examples/gpu_check",
        "version": env!("CARGO_PKG_VERSION"),
        "cuda_build": candle_core::utils::cuda_is_available(),
        "requested_device": args.device,
        "started_unix_s": std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0),
    });
    let want = |part: &str| args.only.is_empty() || args.only.iter().any(|p| p == part);
    // Written after every part: a run cut off by its time limit still leaves what it measured.
    let write = |report: &Value| {
        let text = serde_json::to_string_pretty(report).unwrap_or_else(|e| format!("{e}"));
        if let Err(e) = std::fs::write(&args.out, text + "\n") {
            eprintln!("cannot write {}: {e}", args.out.display());
        }
    };
    if want("host") {
        report["host"] = host::report();
        write(&report);
    }
    let device = match echovla::device::open(&args.device) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("gpu_check: {e}");
            report["device_error"] = json!(e.to_string());
            report["ok"] = json!(false);
            write(&report);
            std::process::exit(2);
        }
    };
    report["device"] = json!({
        "name": echovla::device::name(&device),
        "memory": echovla::device::memory_info(&device)
            .map(|(free, total)| json!({"free_bytes": free, "total_bytes": total})),
    });
    if want("host") {
        // After the first CUDA calls: which libcublas/libcudart the loader picked.
        report["host"]["loaded_libraries"] = host::loaded_cuda_libraries();
    }
    write(&report);
    let mut ok = true;
    if want("parity") {
        let t = Instant::now();
        let parity = parity::run(&args.root, &device);
        ok &= parity["ok"].as_bool().unwrap_or(false);
        report["parity"] = parity;
        report["parity"]["seconds"] = json!(t.elapsed().as_secs_f64());
        write(&report);
    }
    if want("speed") {
        let t = Instant::now();
        let speed = speed::run(
            &args.root,
            &device,
            args.speed_config.as_deref(),
            args.decode_tokens,
            args.batch,
        );
        ok &= speed.get("error").is_none();
        report["speed"] = speed;
        report["speed"]["seconds"] = json!(t.elapsed().as_secs_f64());
    }
    report["ok"] = json!(ok);
    report["seconds"] = json!(started.elapsed().as_secs_f64());
    write(&report);
    eprintln!(
        "gpu_check: {} in {:.0} s, report {}",
        if ok { "ok" } else { "FAILED" },
        started.elapsed().as_secs_f64(),
        args.out.display()
    );
    if !ok {
        std::process::exit(1);
    }
}
