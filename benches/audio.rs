//! Audio path speed: log-mel features and the audio encoder for 5 s and 30 s of audio, on a
//! mid-size random audio config (d_model 512, 8 layers, 8 heads, ffn 2048, output 1024; weights
//! drawn in memory). Results and machine: benches/RESULTS.md.

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use echovla::audio::mel::{FeatureExtractorConfig, LogMelSpectrogram};
use echovla::audio::resample::resample;
use echovla::config::AudioConfig;
use echovla::model::audio_encoder::AudioEncoder;

fn mid_size() -> AudioConfig {
    AudioConfig {
        num_mel_bins: 128,
        encoder_layers: 8,
        encoder_attention_heads: 8,
        encoder_ffn_dim: 2048,
        d_model: 512,
        output_dim: 1024,
        ..AudioConfig::default()
    }
}

/// Speech-like test signal: a gliding harmonic voice with syllable-rate amplitude and some noise.
fn signal(seconds: f64, rate_hz: u32) -> Vec<f32> {
    let n = (seconds * rate_hz as f64) as usize;
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut phase = 0.0f64;
    (0..n)
        .map(|i| {
            let t = i as f64 / rate_hz as f64;
            let f0 = 120.0 + 30.0 * (2.0 * std::f64::consts::PI * 0.7 * t).sin();
            phase += 2.0 * std::f64::consts::PI * f0 / rate_hz as f64;
            let voice: f64 = (1..12).map(|h| (h as f64 * phase).sin() / h as f64).sum();
            let envelope = 0.5 + 0.5 * (2.0 * std::f64::consts::PI * 4.0 * t).sin();
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let noise = (state >> 40) as f64 / (1u64 << 24) as f64 - 0.5;
            (0.2 * envelope * voice + 0.01 * noise) as f32
        })
        .collect()
}

fn bench_audio(c: &mut Criterion) {
    let mel = LogMelSpectrogram::new(FeatureExtractorConfig::omni());
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    let encoder = AudioEncoder::new(&mid_size(), vb).expect("the mid-size config is valid");
    let mut group = c.benchmark_group("audio");
    group.sample_size(10);
    for seconds in [5.0, 30.0] {
        let samples = signal(seconds, 16_000);
        let label = format!("{seconds}s");
        group.bench_with_input(BenchmarkId::new("features", &label), &samples, |b, x| {
            b.iter(|| mel.features(x).expect("non-empty clip"))
        });
        let features = mel.features(&samples).expect("non-empty clip");
        let tensor = features.to_tensor(&Device::Cpu).expect("CPU tensor");
        group.bench_with_input(BenchmarkId::new("encoder", &label), &tensor, |b, x| {
            b.iter(|| encoder.forward(x).expect("valid features"))
        });
        group.bench_with_input(
            BenchmarkId::new("features+encoder", &label),
            &samples,
            |b, x| {
                b.iter(|| {
                    let f = mel.features(x).expect("non-empty clip");
                    encoder
                        .forward(&f.to_tensor(&Device::Cpu).expect("CPU tensor"))
                        .expect("valid features")
                })
            },
        );
        let at_44k1 = signal(seconds, 44_100);
        group.bench_with_input(
            BenchmarkId::new("resample_44k1", &label),
            &at_44k1,
            |b, x| b.iter(|| resample(x, 44_100, 16_000).expect("valid rates")),
        );
    }
    group.finish();
}

criterion_group!(benches, bench_audio);
criterion_main!(benches);
