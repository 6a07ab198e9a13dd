use super::filters::{hertz_to_mel, mel_to_hertz, slaney_mel_filters};
use super::*;

/// A config with a short window so that the brute-force reference below stays cheap.
fn short_cfg(chunk_length: usize, padding_value: f32) -> FeatureExtractorConfig {
    FeatureExtractorConfig {
        feature_size: 40,
        sampling_rate: 16_000,
        hop_length: 160,
        chunk_length,
        n_fft: 400,
        padding_value,
        dither: 0.0,
    }
}

/// The reference algorithm literally: pad to n_samples, every frame, global max, drop to valid frames.
fn brute_force(mel: &LogMelSpectrogram, samples: &[f32]) -> Features {
    let cfg = mel.config();
    let signal = PaddedSignal::new(samples, cfg);
    let mut raw = Vec::new();
    mel.raw_frames(&signal, 0..cfg.nb_max_frames(), &mut raw);
    let log_max = max_of(&raw);
    let n = cfg.valid_frames(samples.len());
    mel.finalize(&raw[..n * cfg.feature_size], log_max)
}

fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut state = seed;
    (0..n)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.8
        })
        .collect()
}

#[test]
fn skipping_padding_frames_is_exact() {
    // 1 s window = 16 000 samples, 100 frames. Lengths cover: shorter than the centre padding, a
    // partial hop, mid-window, and clips whose end the reflection folds back (within 200 samples of
    // the window end), exactly the window, and longer than it (truncated).
    for padding_value in [0.0f32, 0.25] {
        let mel = LogMelSpectrogram::new(short_cfg(1, padding_value));
        for n in [
            1usize, 150, 199, 200, 201, 1_000, 8_123, 15_700, 15_801, 15_900, 15_999, 16_000,
            17_000,
        ] {
            let x = noise(n, n as u64);
            let fast = mel.features(&x).unwrap();
            let slow = brute_force(&mel, &x);
            assert_eq!(fast, slow, "n = {n}, padding {padding_value}");
        }
    }
}

#[test]
fn a_loud_tail_beyond_the_valid_frames_sets_the_floor() {
    // The last valid frame is centred before the clip end; the next frames still see the loud tail,
    // and the reference's global max includes them.
    let mel = LogMelSpectrogram::new(short_cfg(1, 0.0));
    let mut x = vec![1e-4f32; 1_601];
    x[1_600] = 1.0;
    assert_eq!(mel.features(&x).unwrap(), brute_force(&mel, &x));
}

#[test]
fn silence_floors_at_the_padding_frame() {
    let mel = LogMelSpectrogram::new(short_cfg(1, 0.0));
    let f = mel.features(&[0.0; 480]).unwrap();
    assert_eq!(f.n_frames, 3);
    assert_eq!(f.log_max, -10.0);
    assert!(f.data.iter().all(|v| *v == (-10.0 + 4.0) / 4.0));
}

#[test]
fn valid_frames_and_mask_follow_the_hop() {
    let cfg = FeatureExtractorConfig::omni();
    assert_eq!(cfg.n_samples(), 4_800_000);
    assert_eq!(cfg.nb_max_frames(), 30_000);
    assert_eq!(cfg.valid_frames(1), 1);
    assert_eq!(cfg.valid_frames(160), 1);
    assert_eq!(cfg.valid_frames(161), 2);
    assert_eq!(cfg.valid_frames(84_950), 531);
    assert_eq!(cfg.valid_frames(10_000_000), 30_000);
    let mel = LogMelSpectrogram::new(short_cfg(1, 0.0));
    let mask = mel.features(&noise(321, 1)).unwrap().attention_mask();
    assert_eq!(mask.len(), 100);
    assert_eq!(mask.iter().sum::<i64>(), 3);
    assert_eq!(&mask[..4], &[1, 1, 1, 0]);
}

#[test]
fn filter_bank_is_slaney_normalised() {
    // Slaney area normalisation: each filter's weights integrate (in Hz) to 1; the 40 Hz bin grid
    // resolves that for the wide filters of the log region.
    let filters = slaney_mel_filters(201, 128, 16_000);
    assert_eq!(filters.len(), 128);
    for (m, f) in filters.iter().enumerate().skip(110) {
        let area: f64 = f.weights.iter().sum::<f64>() * 40.0;
        assert!((area - 1.0).abs() < 0.03, "filter {m}: area {area}");
    }
    // Every filter is non-empty at this resolution, and the last one ends at 8 kHz (bin 200).
    assert!(filters.iter().all(|f| !f.weights.is_empty()));
    let last = &filters[127];
    assert!(last.start + last.weights.len() <= 201);
    assert!((hertz_to_mel(1000.0) - 15.0).abs() < 1e-12);
    assert!((mel_to_hertz(hertz_to_mel(5123.0)) - 5123.0).abs() < 1e-9);
}

#[test]
fn config_from_sections() {
    let omni = FeatureExtractorConfig::from_section(&serde_json::json!({}), "m").unwrap();
    assert_eq!(omni, FeatureExtractorConfig::omni());
    // Missing fields take WhisperFeatureExtractor's class defaults.
    let partial = FeatureExtractorConfig::from_section(
        &serde_json::json!({"feature_extractor_type": "WhisperFeatureExtractor", "feature_size": 128}),
        "m",
    )
    .unwrap();
    assert_eq!((partial.feature_size, partial.chunk_length), (128, 30));
    let err =
        FeatureExtractorConfig::from_section(&serde_json::json!({"dither": 0.1}), "model/dir")
            .unwrap_err()
            .to_string();
    assert!(err.contains("model/dir") && err.contains("dither"), "{err}");
    let err = FeatureExtractorConfig::from_section(&serde_json::json!({"hop_length": 0}), "m")
        .unwrap_err()
        .to_string();
    assert!(err.contains("hop_length"), "{err}");
    let err = FeatureExtractorConfig::from_section(&serde_json::json!({"n_fft": "big"}), "m")
        .unwrap_err()
        .to_string();
    assert!(err.contains("n_fft") || err.contains("invalid"), "{err}");
    let err = FeatureExtractorConfig::from_section(
        &serde_json::json!({"feature_extractor_type": "Wav2Vec2FeatureExtractor"}),
        "m",
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("Wav2Vec2FeatureExtractor"), "{err}");
}

#[test]
fn empty_clip_is_an_error() {
    let mel = LogMelSpectrogram::new(short_cfg(1, 0.0));
    assert!(matches!(mel.features(&[]), Err(MelError::Empty)));
}

#[test]
fn frames_from_a_prefix_are_final() {
    let mel = LogMelSpectrogram::new(short_cfg(1, 0.0));
    let x = noise(9_000, 5);
    let whole = mel.features(&x).unwrap();
    for prefix in [0usize, 199, 200, 201, 359, 360, 5_000] {
        let done = mel.final_frames(prefix);
        let mut raw = Vec::new();
        mel.raw_frames(
            &PaddedSignal::new(&x[..prefix], mel.config()),
            0..done,
            &mut raw,
        );
        let log_max = mel.complete_raw(&x, &mut raw).unwrap();
        let n = mel.config().valid_frames(x.len());
        assert_eq!(
            mel.finalize(&raw[..n * 40], log_max),
            whole,
            "prefix {prefix}"
        );
    }
    assert_eq!(mel.final_frames(199), 0);
    assert_eq!(mel.final_frames(200), 1);
    assert_eq!(mel.final_frames(359), 1);
    assert_eq!(mel.final_frames(360), 2);
    // The last of the window's 100 frames reaches past its end: the reflection decides it.
    assert_eq!(mel.final_frames(1_000_000), 99);
}
