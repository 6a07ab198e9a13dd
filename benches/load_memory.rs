//! Peak RSS of loading a checkpoint, against the bytes of its weights (issue 12, "lean load"): the
//! mid-size model (`support/mid.rs`, 1.84 GB in f32) is written once as a thinker-only checkpoint,
//! then loaded in a fresh child process per loader, which reports its `VmHWM`:
//! - `echovla`: `Pipeline::load` (headers read once, each tensor read from the file into its own
//!   buffer);
//! - `mmap-copy`: what the loader did before — candle's `MmapedSafetensors`, each tensor copied
//!   out of the mapping that stays resident — as the side-by-side peer.
//!
//! `cargo bench --bench load_memory [-- DIR]` (DIR keeps the checkpoint for reuse).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use echovla::config::ModelConfig;
use echovla::model::thinker::Thinker;
use echovla::pipeline::Pipeline;
use echovla::weights::LoadOptions;

#[path = "support/mid.rs"]
mod mid;

#[path = "support/rss.rs"]
mod rss;

fn status(field: &str) -> u64 {
    rss::status_bytes("/proc/self/status", field)
}

/// The mid-size thinker with random weights, saved in the thinker-only layout with the real
/// tokenizer and default processor settings.
fn write_checkpoint(dir: &Path) {
    std::fs::create_dir_all(dir).expect("checkpoint dir");
    let config_json = mid::mid_config();
    let config = ModelConfig::from_json_str(&config_json.to_string(), "mid").expect("mid config");
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    Thinker::new(&config.thinker, vb).expect("thinker");
    let tensors: HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .expect("varmap")
        .iter()
        .map(|(name, var)| (name.clone(), var.as_tensor().clone()))
        .collect();
    candle_core::safetensors::save(&tensors, dir.join("model.safetensors")).expect("save");
    std::fs::write(dir.join("config.json"), config_json.to_string()).expect("config");
    let tokenizer = mid::root().join("tests/fixtures/tokenizers/qwen2-real");
    for f in ["tokenizer.json", "tokenizer_config.json"] {
        std::fs::copy(tokenizer.join(f), dir.join(f)).expect("tokenizer");
    }
}

fn weight_bytes(dir: &Path) -> u64 {
    std::fs::metadata(dir.join("model.safetensors")).map_or(0, |m| m.len())
}

fn child(loader: &str, dir: &Path) {
    let before = status("VmRSS:");
    // Measured while what was loaded is still alive.
    let report = || println!("{} {} {}", before, status("VmHWM:"), status("VmRSS:"));
    match loader {
        "echovla" => {
            // As `echovla serve` sets it up (src/malloc.rs).
            echovla::malloc::init();
            let p = Pipeline::load(
                &dir.to_string_lossy(),
                &Device::Cpu,
                &LoadOptions::default(),
            )
            .expect("load");
            std::hint::black_box(&p);
            report();
        }
        "mmap-copy" => {
            // SAFETY: the bench's own file, not modified while mapped.
            let st = unsafe {
                candle_core::safetensors::MmapedSafetensors::new(dir.join("model.safetensors"))
            }
            .expect("mmap");
            let tensors: Vec<Tensor> = st
                .tensors()
                .into_iter()
                .map(|(name, _)| st.load(&name, &Device::Cpu).expect("tensor"))
                .collect();
            std::hint::black_box(&tensors);
            report();
        }
        other => panic!("unknown loader {other}"),
    }
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    if let [flag, loader, dir] = args.as_slice() {
        if flag == "--child" {
            return child(loader, Path::new(dir));
        }
    }
    let keep = args.first().map(PathBuf::from);
    let tmp = tempfile::tempdir().expect("temp dir");
    let dir = keep.unwrap_or_else(|| tmp.path().join("mid"));
    if !dir.join("model.safetensors").is_file() {
        eprintln!("writing the mid-size checkpoint to {}", dir.display());
        write_checkpoint(&dir);
    }
    let weights = weight_bytes(&dir) as f64;
    println!("weights: {:.2} GB ({})", weights / 1e9, dir.display());
    println!("| loader | RSS before (GB) | peak RSS (GB) | peak / weights | RSS after load (GB) |");
    println!("|---|---:|---:|---:|---:|");
    let exe = std::env::current_exe().expect("bench executable");
    for loader in ["echovla", "mmap-copy"] {
        let out = Command::new(&exe)
            .args(["--child", loader, &dir.to_string_lossy()])
            .output()
            .expect("child runs");
        let text = String::from_utf8_lossy(&out.stdout);
        let v: Vec<f64> = text
            .split_whitespace()
            .filter_map(|x| x.parse().ok())
            .collect();
        if let [before, peak, after] = v.as_slice() {
            println!(
                "| {loader} | {:.2} | {:.2} | {:.2} | {:.2} |",
                before / 1e9,
                peak / 1e9,
                peak / weights,
                after / 1e9
            );
        } else {
            println!(
                "| {loader} | failed: {} |",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
    }
}
