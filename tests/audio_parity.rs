//! Parity of the audio path with transformers on the committed fixtures: WAV → 16 kHz → log-mel
//! (`input_features`, `feature_attention_mask`) → audio tower (`audio_embeds`).

mod common;

use std::collections::BTreeSet;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{fixture, reference, rel_l2};
use echovla::audio::mel::{FeatureExtractorConfig, Features, LogMelSpectrogram};
use echovla::audio::wav::{read_wav_file, AudioLimits};
use echovla::config::load_processor_sections;
use echovla::model::audio_encoder::{output_len, AudioEncoder};
use echovla::weights::{Checkpoint, LoadOptions};

struct Audio {
    mel: LogMelSpectrogram,
    encoder: AudioEncoder,
    checkpoint: Checkpoint,
}

fn load(model: &str) -> Audio {
    let dir = fixture(&format!("models/{model}"));
    let checkpoint =
        Checkpoint::open(dir.to_str().unwrap(), &Device::Cpu, &LoadOptions::default()).unwrap();
    let sections = load_processor_sections(&dir).unwrap();
    let cfg = FeatureExtractorConfig::from_section(&sections.feature_extractor, model).unwrap();
    assert_eq!(
        cfg,
        FeatureExtractorConfig::omni(),
        "{model}: processor config as released"
    );
    let encoder = AudioEncoder::new(
        &checkpoint.config.thinker.audio_config,
        checkpoint.var_builder().pp("audio_tower"),
    )
    .unwrap();
    Audio {
        mel: LogMelSpectrogram::new(cfg),
        encoder,
        checkpoint,
    }
}

fn features_of(audio: &Audio, case: &str) -> Features {
    let clip = read_wav_file(
        &fixture(&format!("cases/{case}/audio.wav")),
        &AudioLimits::default(),
    )
    .unwrap();
    audio.mel.clip_features(&clip).unwrap()
}

/// Checks one case; returns (features rel L2, embeddings rel L2).
fn check_case(audio: &Audio, case: &str, feature_tol: f64, embed_tol: f64) -> (f64, f64) {
    let r = reference(&format!("cases/{case}/reference.safetensors"));
    let features = features_of(audio, case);
    let want = &r["input_features"];
    assert_eq!(
        want.dims(),
        &[features.n_mels, features.n_frames],
        "{case}: frames"
    );
    let got = features.to_tensor(&Device::Cpu).unwrap();
    let feature_err = rel_l2(&got, want).unwrap();
    assert!(
        feature_err < feature_tol,
        "{case}: input_features rel L2 {feature_err:.3e}"
    );
    let mask = r["feature_attention_mask"].to_vec1::<i64>().unwrap();
    assert_eq!(
        features.attention_mask(),
        mask,
        "{case}: feature_attention_mask"
    );

    let embeds = audio.encoder.forward(&got).unwrap();
    let want = &r["audio_embeds"];
    assert_eq!(embeds.dims(), want.dims(), "{case}: audio_embeds shape");
    assert_eq!(embeds.dim(0).unwrap(), output_len(features.n_frames));
    let embed_err = rel_l2(&embeds, want).unwrap();
    assert!(
        embed_err < embed_tol,
        "{case}: audio_embeds rel L2 {embed_err:.3e}"
    );
    eprintln!(
        "{case}: input_features rel L2 {feature_err:.2e}, audio_embeds rel L2 {embed_err:.2e}"
    );
    (feature_err, embed_err)
}

#[test]
fn short_clip_one_partial_chunk() {
    check_case(&load("tiny-omni"), "audio_short", 1e-5, 1e-4);
}

#[test]
fn mid_clip_with_partial_odd_last_chunk() {
    check_case(&load("tiny-omni"), "audio_mid", 1e-5, 1e-4);
}

#[test]
fn long_clip_of_sixty_seconds() {
    check_case(&load("tiny-omni"), "audio_long", 1e-5, 1e-4);
}

#[test]
fn odd_n_window_on_the_thinker_only_checkpoint() {
    let audio = load("tiny-thinker");
    assert_eq!(audio.checkpoint.config.thinker.audio_config.n_window, 49);
    check_case(&audio, "audio_thinker_mid", 1e-5, 1e-4);
}

#[test]
fn resampled_44k1_stereo_24_bit() {
    // The reference ran librosa.load (channel mean, soxr-HQ) on the same file; here rubato with a
    // soxr-fitted kernel. The acceptance bound is 1e-2; measured 6.6e-5 (features), 2.4e-5 (embeds).
    let (features, _) = check_case(&load("tiny-omni"), "audio_mid_44k_stereo", 1e-3, 1e-3);
    assert!(features < 1e-2);
}

#[test]
fn features_do_not_depend_on_the_processor_layout() {
    // tiny-omni has the released flat preprocessor_config.json, tiny-thinker transformers 5's nested
    // processor_config.json: both must give the same extractor.
    for model in ["tiny-omni", "tiny-thinker"] {
        let sections = load_processor_sections(&fixture(&format!("models/{model}"))).unwrap();
        let cfg = FeatureExtractorConfig::from_section(&sections.feature_extractor, model).unwrap();
        assert_eq!(cfg, FeatureExtractorConfig::omni(), "{model}");
    }
}

#[test]
fn encoder_reads_exactly_the_checkpoint_audio_tower() {
    // Build on a VarMap (which records every tensor the encoder asks for) and compare with the
    // checkpoint's audio_tower keys; audio_bos_eos_token is stored but unused by the forward.
    let audio = load("tiny-omni");
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    AudioEncoder::new(&audio.checkpoint.config.thinker.audio_config, vb).unwrap();
    let read: BTreeSet<String> = map.data().lock().unwrap().keys().cloned().collect();
    let stored: BTreeSet<String> = audio
        .checkpoint
        .shards()
        .infos()
        .into_iter()
        .filter_map(|(name, _)| {
            name.strip_prefix("thinker.audio_tower.")
                .map(str::to_string)
        })
        .filter(|name| name != "audio_bos_eos_token.weight")
        .collect();
    assert_eq!(read, stored);
}

#[test]
fn batched_audios_match_the_references() {
    // Two clips in one forward_batch, as get_audio_features packs several audios.
    let audio = load("tiny-omni");
    let clips = ["audio_mid", "audio_short"];
    let features: Vec<Tensor> = clips
        .iter()
        .map(|c| features_of(&audio, c).to_tensor(&Device::Cpu).unwrap())
        .collect();
    let out = audio.encoder.forward_batch(&features).unwrap();
    for (case, got) in clips.iter().zip(&out) {
        let r = reference(&format!("cases/{case}/reference.safetensors"));
        let err = rel_l2(got, &r["audio_embeds"]).unwrap();
        assert!(err < 1e-4, "{case}: {err:.3e}");
    }
}
