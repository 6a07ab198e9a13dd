//! Vision benchmarks: preprocessing of the 1600×900 camera JPEG (decode, then resize + normalise +
//! patchify with the released processor config) and the vision encoder on a mid-size random config.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use criterion::{criterion_group, criterion_main, Criterion};
use echovla::config::VisionConfig;
use echovla::model::vision_encoder::VisionEncoder;
use echovla::vision::{decode_image, DecodeLimits, ImageProcessor, PixelBounds};

fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

fn preprocessing(c: &mut Criterion) {
    let jpeg =
        std::fs::read(fixture("cases/vision_resize_1600x900/image.jpg")).expect("fixture JPEG");
    let processor =
        ImageProcessor::from_model_dir(&fixture("models/tiny-omni")).expect("processor");
    let limits = DecodeLimits::default();
    let image = decode_image(&jpeg, "cam.jpg", &limits).expect("decodes");
    let mut group = c.benchmark_group("vision_preprocess_1600x900");
    group.sample_size(20);
    group.bench_function("decode_jpeg", |b| {
        b.iter(|| decode_image(&jpeg, "cam.jpg", &limits).expect("decodes"))
    });
    // Released bounds: resized to 896×1596, 7296 patches.
    group.bench_function("preprocess_full_res", |b| {
        b.iter(|| {
            processor
                .preprocess(&image, PixelBounds::default(), "cam")
                .expect("preprocesses")
        })
    });
    group.bench_function("decode_and_preprocess_full_res", |b| {
        b.iter(|| {
            let image = decode_image(&jpeg, "cam.jpg", &limits).expect("decodes");
            processor
                .preprocess(&image, PixelBounds::default(), "cam")
                .expect("preprocesses")
        })
    });
    group.finish();
}

/// hidden 640, depth 8, 10 heads (head_dim 64), fullatt [3, 7], out 1024; random weights in memory.
fn mid_config() -> VisionConfig {
    serde_json::from_value(serde_json::json!({
        "depth": 8, "hidden_size": 640, "num_heads": 10, "intermediate_size": 1728,
        "fullatt_block_indexes": [3, 7], "out_hidden_size": 1024,
    }))
    .expect("a valid vision config")
}

fn random_weights(cfg: &VisionConfig) -> HashMap<String, Tensor> {
    let dev = Device::Cpu;
    let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
    let merged = h * 4;
    let mut w = HashMap::new();
    let mut put = |name: String, shape: &[usize]| {
        let fan_in = if shape.len() > 1 {
            shape[1..].iter().product::<usize>()
        } else {
            1
        };
        let std = if shape.len() > 1 {
            (1.0 / fan_in as f64).sqrt()
        } else {
            0.1
        };
        let t = Tensor::randn(0f32, std as f32, shape, &dev).expect("random tensor");
        let t = if name.contains("norm") || name.contains("ln_q") {
            (t + 1.0).expect("shift")
        } else {
            t
        };
        w.insert(name, t);
    };
    put("patch_embed.proj.weight".into(), &[h, 3, 2, 14, 14]);
    for b in 0..cfg.depth {
        let p = format!("blocks.{b}");
        put(format!("{p}.norm1.weight"), &[h]);
        put(format!("{p}.norm2.weight"), &[h]);
        for n in ["q", "k", "v", "proj"] {
            put(format!("{p}.attn.{n}.weight"), &[h, h]);
            put(format!("{p}.attn.{n}.bias"), &[h]);
        }
        for n in ["gate_proj", "up_proj"] {
            put(format!("{p}.mlp.{n}.weight"), &[i, h]);
            put(format!("{p}.mlp.{n}.bias"), &[i]);
        }
        put(format!("{p}.mlp.down_proj.weight"), &[h, i]);
        put(format!("{p}.mlp.down_proj.bias"), &[h]);
    }
    put("merger.ln_q.weight".into(), &[h]);
    put("merger.mlp.0.weight".into(), &[merged, merged]);
    put("merger.mlp.0.bias".into(), &[merged]);
    put("merger.mlp.2.weight".into(), &[cfg.out_hidden_size, merged]);
    put("merger.mlp.2.bias".into(), &[cfg.out_hidden_size]);
    w
}

fn encoder(c: &mut Criterion) {
    // As `echovla serve` (src/malloc.rs); `GLIBC_TUNABLES=` (any value) keeps glibc's defaults.
    echovla::malloc::init();
    let cfg = mid_config();
    let vb = VarBuilder::from_tensors(random_weights(&cfg), DType::F32, &Device::Cpu);
    let enc = VisionEncoder::new(&cfg, vb).expect("encoder");
    let mut group = c.benchmark_group("vision_encoder_mid");
    group.sample_size(10);
    // The camera image at 401408 max pixels: 448×840, grid (1, 32, 60), 1920 patches, 480 tokens;
    // and a 4-frame clip of 280×392 frames (grid (2, 20, 28), 1120 patches).
    for (name, grid) in [
        ("image_32x60", [1usize, 32, 60]),
        ("clip_2x20x28", [2, 20, 28]),
    ] {
        let rows = grid.iter().product::<usize>();
        let pixels = Tensor::randn(0f32, 1.0, (rows, 1176), &Device::Cpu).expect("pixels");
        group.bench_function(name, |b| {
            b.iter(|| enc.forward(&pixels, &[grid]).expect("forward"))
        });
    }
    group.finish();
}

criterion_group!(benches, preprocessing, encoder);
criterion_main!(benches);
