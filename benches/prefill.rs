//! Prefill compute on the CPU (issue 12, "fast GEMM"): a raw f32 matmul of the decoder's MLP shape
//! and a 472-token prefill of the mid-size decoder (`support/mid.rs`), in GFLOP/s. For an A/B of a
//! GEMM setting, keep a copy of this bench's binary from before the change and run both in turn.
//!
//! `cargo bench --bench prefill [-- REPS]`.

use std::time::Instant;

use candle_core::{Device, Tensor};
use echovla::model::text::Positions3;

#[path = "support/mid.rs"]
mod mid;
use mid::median;

fn main() {
    echovla::threads::init();
    echovla::malloc::init();
    let reps: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(5);
    let dev = Device::Cpu;
    // The MLP up-projection of the mid model over a 472-token prompt.
    let (m, k, n) = (472, 1024, 2816);
    let x = Tensor::randn(0f32, 1.0, (m, k), &dev).expect("x");
    let w = Tensor::randn(0f32, 0.02, (n, k), &dev).expect("w");
    let wt = w.t().expect("t");
    let flops = 2.0 * (m * k * n) as f64;
    let report = |name: &str, f: &dyn Fn()| {
        let times: Vec<f64> = (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect();
        let best = times.iter().copied().fold(f64::INFINITY, f64::min);
        let s = median(times);
        println!(
            "{name} {m}x{k} · {k}x{n}: {:.2} ms, {:.1} GFLOP/s (best {:.1})",
            s * 1e3,
            flops / s / 1e9,
            flops / best / 1e9
        );
    };
    report("candle matmul", &|| {
        std::hint::black_box(x.matmul(&wt).expect("matmul"));
    });
    let xs: Vec<f32> = x.flatten_all().and_then(|t| t.to_vec1()).expect("x");
    let ws: Vec<f32> = w.flatten_all().and_then(|t| t.to_vec1()).expect("w");
    echovla::threads::on_pool(|| {
        report("model::gemm", &|| {
            std::hint::black_box(echovla::model::gemm::matmul_t(&xs, &ws, n, k));
        });
        report("model::packed_gemm", &|| {
            std::hint::black_box(echovla::model::packed_gemm::matmul_t(&xs, &ws, n, k));
        });
    });

    let pipeline = mid::mid_pipeline().expect("mid model");
    let text = &pipeline.thinker.text;
    let ids: Vec<u32> = (0..472u32).map(|i| 1000 + i * 7).collect();
    let embeds = text.embed(&ids).expect("embed");
    let positions = Positions3::text(0, ids.len());
    // 12 layers of q/k/v/o (1024² + 2·1024·256 + 1024²) and MLP (3·1024·2816) per token, ×2 FLOP.
    let per_token =
        12.0 * 2.0 * (2.0 * 1024.0 * 1024.0 + 2.0 * 1024.0 * 256.0 + 3.0 * 1024.0 * 2816.0);
    let times: Vec<f64> = (0..reps)
        .map(|_| {
            let mut cache = text.new_cache();
            let t = Instant::now();
            echovla::threads::on_pool(|| {
                std::hint::black_box(
                    pipeline
                        .thinker
                        .prefill(&embeds, &positions, &mut cache)
                        .expect("prefill"),
                );
            });
            t.elapsed().as_secs_f64()
        })
        .collect();
    let s = median(times);
    println!(
        "decoder prefill, 472 tokens: {:.0} ms, {:.1} GFLOP/s (projections and MLP only)",
        s * 1e3,
        per_token * ids.len() as f64 / s / 1e9
    );
}
