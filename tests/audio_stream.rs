//! Chunk-wise (streaming) audio encoding against whole-clip encoding on the fixtures' speech.

mod common;

use std::sync::Arc;

use candle_core::Device;
use common::{fixture, reference, rel_l2};
use echovla::audio::mel::{FeatureExtractorConfig, LogMelSpectrogram};
use echovla::audio::resample::resample;
use echovla::audio::wav::{read_wav_file, AudioClip, AudioLimits};
use echovla::model::audio_encoder::AudioEncoder;
use echovla::model::audio_stream::{ClampPolicy, StreamOutput, StreamingAudioEncoder};
use echovla::weights::{Checkpoint, LoadOptions};

fn encoder(model: &str) -> Arc<AudioEncoder> {
    let dir = fixture(&format!("models/{model}"));
    let ckpt =
        Checkpoint::open(dir.to_str().unwrap(), &Device::Cpu, &LoadOptions::default()).unwrap();
    let enc = AudioEncoder::new(
        &ckpt.config.thinker.audio_config,
        ckpt.var_builder().pp("audio_tower"),
    );
    Arc::new(enc.unwrap())
}

fn clip(case: &str) -> AudioClip {
    read_wav_file(
        &fixture(&format!("cases/{case}/audio.wav")),
        &AudioLimits::default(),
    )
    .unwrap()
}

fn stream(
    enc: &Arc<AudioEncoder>,
    mel: &Arc<LogMelSpectrogram>,
    clip: &AudioClip,
    piece: usize,
    policy: ClampPolicy,
) -> (StreamOutput, usize) {
    let mut s =
        StreamingAudioEncoder::new(enc.clone(), mel.clone(), clip.sample_rate_hz, policy).unwrap();
    for samples in clip.samples.chunks(piece) {
        s.push(samples).unwrap();
    }
    let before_finish = s.chunks_encoded();
    (s.finish().unwrap(), before_finish)
}

/// Whole-clip features and embeddings through the same resampler.
fn whole(
    enc: &AudioEncoder,
    mel: &LogMelSpectrogram,
    clip: &AudioClip,
) -> (echovla::audio::mel::Features, candle_core::Tensor) {
    let samples = resample(&clip.samples, clip.sample_rate_hz, 16_000).unwrap();
    let features = mel.features(&samples).unwrap();
    let embeds = enc
        .forward(&features.to_tensor(&Device::Cpu).unwrap())
        .unwrap();
    (features, embeds)
}

fn omni_mel() -> Arc<LogMelSpectrogram> {
    Arc::new(LogMelSpectrogram::new(FeatureExtractorConfig::omni()))
}

#[test]
fn chunk_wise_equals_whole_on_the_multi_chunk_clip() {
    let (enc, mel, clip) = (encoder("tiny-omni"), omni_mel(), clip("audio_mid"));
    let (want_features, want) = whole(&enc, &mel, &clip);
    // 100 ms pieces: 531 frames = 200 + 200 + 131; both full chunks are encoded before the end.
    let (out, early) = stream(&enc, &mel, &clip, 1_600, ClampPolicy::Exact);
    assert_eq!(early, 2, "full chunks encoded while samples arrive");
    assert_eq!(
        out.stats.chunks_at_finish, 1,
        "only the tail chunk is left for finish"
    );
    assert_eq!(
        out.features, want_features,
        "streamed log-mel equals the whole-clip log-mel"
    );
    let err = rel_l2(&out.embeds, &want).unwrap();
    assert!(err < 1e-5, "chunk-wise vs whole: rel L2 {err:.3e}");
    // And both match transformers.
    let r = reference("cases/audio_mid/reference.safetensors");
    assert!(rel_l2(&out.embeds, &r["audio_embeds"]).unwrap() < 1e-4);
}

#[test]
fn push_sizes_do_not_matter() {
    let (enc, mel, clip) = (encoder("tiny-omni"), omni_mel(), clip("audio_short"));
    let (a, _) = stream(&enc, &mel, &clip, 1, ClampPolicy::Exact);
    let (b, _) = stream(&enc, &mel, &clip, 4_321, ClampPolicy::Exact);
    assert_eq!(a.features, b.features);
    assert!(rel_l2(&a.embeds, &b.embeds).unwrap() < 1e-7);
}

#[test]
fn odd_n_window_streams_exactly() {
    // n_window 49: chunks of 98 frames, 49 rows, so pooling pairs straddle chunk boundaries.
    let (enc, mel, clip) = (encoder("tiny-thinker"), omni_mel(), clip("audio_mid"));
    let (_, want) = whole(&enc, &mel, &clip);
    let (out, early) = stream(&enc, &mel, &clip, 800, ClampPolicy::Exact);
    assert_eq!(early, 5);
    let err = rel_l2(&out.embeds, &want).unwrap();
    assert!(err < 1e-5, "rel L2 {err:.3e}");
}

#[test]
fn streaming_44k1_stereo_resamples_on_the_fly() {
    let (enc, mel, clip) = (
        encoder("tiny-omni"),
        omni_mel(),
        clip("audio_mid_44k_stereo"),
    );
    let (want_features, want) = whole(&enc, &mel, &clip);
    let (out, _) = stream(&enc, &mel, &clip, 441 * 3, ClampPolicy::Exact);
    assert_eq!(out.features, want_features);
    assert!(rel_l2(&out.embeds, &want).unwrap() < 1e-5);
}

#[test]
fn running_clamp_effect_on_sixty_seconds_of_speech() {
    // Measurement of the one non-chunk-local step (the log-mel floor at global max − 8), recorded in
    // benches/RESULTS.md. Exact policy: equal to whole-clip encoding; Running: the figures below.
    let (enc, mel, clip) = (encoder("tiny-omni"), omni_mel(), clip("audio_long"));
    let (want_features, want) = whole(&enc, &mel, &clip);
    let (exact, early) = stream(&enc, &mel, &clip, 1_600, ClampPolicy::Exact);
    assert_eq!(early, 30, "all 30 full chunks before the end");
    assert!(rel_l2(&exact.embeds, &want).unwrap() < 1e-5);
    assert_eq!(exact.stats.chunks_reencoded, exact.stats.chunks_stale);

    let (running, _) = stream(&enc, &mel, &clip, 1_600, ClampPolicy::Running);
    let s = running.stats;
    assert_eq!(s.chunks_stale, exact.stats.chunks_stale);
    assert_eq!(s.chunks_reencoded, 0);
    let err = rel_l2(&running.embeds, &want).unwrap();
    if s.chunks_stale == 0 {
        assert!(err < 1e-5);
    } else {
        assert!(err > 1e-7, "stale chunks must show in the embeddings");
    }
    let floored = want_features
        .data
        .iter()
        .filter(|v| **v == (want_features.log_max - 8.0 + 4.0) / 4.0)
        .count() as f64
        / want_features.data.len() as f64;
    eprintln!(
        "audio_long: {} of {} early chunks stale (max shortfall {:.3} log10 units), running-max \
         embeddings rel L2 {err:.2e}; {:.2}% of whole-clip feature values sit on the floor",
        s.chunks_stale,
        s.chunks_early,
        s.max_shortfall,
        100.0 * floored
    );
}
