//! Acoustic arousal features on synthetic signals, and the ordering of emotional variants on
//! committed espeak-ng speech (tests/fixtures/tools/README.md).

#[allow(unused_imports)] // tests/common re-exports helpers this test does not use
mod common;

use echovla::audio::arousal::{
    acoustic_arousal, arousal_from_features, ArousalRanges, FeatureRange,
};
use echovla::audio::augment::{make_variant, VariantParams};
use echovla::audio::wav::{read_wav_file, AudioLimits};
use echovla::plan::Emotion;

const SR: u32 = 16_000;

fn synth(seconds: f64, f: impl Fn(f64) -> f64) -> Vec<f32> {
    (0..(SR as f64 * seconds) as usize)
        .map(|i| f(i as f64 / SR as f64) as f32)
        .collect()
}

fn sine(freq: f64, t: f64) -> f64 {
    (2.0 * std::f64::consts::PI * freq * t).sin()
}

#[test]
fn f0_of_a_150_hz_harmonic_tone() {
    let x = synth(1.0, |t| {
        0.3 * (1..=6)
            .map(|h| sine(150.0 * h as f64, t) / h as f64)
            .sum::<f64>()
    });
    let r = acoustic_arousal(&x, SR, &ArousalRanges::default(), "tone").expect("valid audio");
    eprintln!("F0 of the 150 Hz tone: {:.3} Hz", r.f0_hz);
    assert!((r.f0_hz - 150.0).abs() / 150.0 < 0.02, "{}", r.f0_hz);
    assert!(r.voiced_fraction > 0.95, "{}", r.voiced_fraction);
}

#[test]
fn centroid_of_a_known_spectrum() {
    // Magnitudes 1, 0.5, 0.25 at 500, 1500, 3000 Hz: centroid (500 + 750 + 750) / 1.75 Hz.
    let x = synth(1.0, |t| {
        0.2 * (sine(500.0, t) + 0.5 * sine(1500.0, t) + 0.25 * sine(3000.0, t))
    });
    let r = acoustic_arousal(&x, SR, &ArousalRanges::default(), "spectrum").expect("valid audio");
    let expected = 2000.0 / 1.75;
    eprintln!(
        "centroid: {:.2} Hz vs {expected:.2} Hz",
        r.spectral_centroid_hz
    );
    assert!(
        (r.spectral_centroid_hz - expected).abs() / expected < 0.02,
        "{} vs {expected}",
        r.spectral_centroid_hz
    );
    // Off-bin frequencies too: a single 1234 Hz tone.
    let x = synth(1.0, |t| 0.3 * sine(1234.0, t));
    let r = acoustic_arousal(&x, SR, &ArousalRanges::default(), "tone").expect("valid audio");
    eprintln!(
        "centroid of a 1234 Hz tone: {:.2} Hz",
        r.spectral_centroid_hz
    );
    assert!(
        (r.spectral_centroid_hz - 1234.0).abs() / 1234.0 < 0.02,
        "{}",
        r.spectral_centroid_hz
    );
}

#[test]
fn tempo_of_a_120_bpm_click_track() {
    let x = synth(12.0, |t| {
        let phase = t % 0.5; // a click every 0.5 s
        if phase < 0.01 {
            0.8 * sine(1000.0, phase) * (-phase / 0.0025).exp()
        } else {
            0.0
        }
    });
    let r = acoustic_arousal(&x, SR, &ArousalRanges::default(), "clicks").expect("valid audio");
    eprintln!("tempo of the 120 BPM click track: {:.2} BPM", r.tempo_bpm);
    assert!(
        (r.tempo_bpm - 120.0).abs() / 120.0 < 0.03,
        "{}",
        r.tempo_bpm
    );
}

#[test]
fn rms_and_the_formula() {
    let x = synth(1.0, |t| 0.1 * sine(440.0, t));
    let r = acoustic_arousal(&x, SR, &ArousalRanges::default(), "sine").expect("valid audio");
    assert!(
        (r.rms_energy - 0.1 / 2f64.sqrt()).abs() < 1e-3,
        "{}",
        r.rms_energy
    );
    assert_eq!(r.arousal, arousal_from_features(&r.normalised));
    assert!((r.normalised.rms - r.rms_energy / 0.2).abs() < 1e-12);
    // Overriding a range changes the normalisation (and so the arousal).
    let ranges = ArousalRanges {
        rms: FeatureRange::new(0.0, 0.05),
        ..ArousalRanges::default()
    };
    let louder = acoustic_arousal(&x, SR, &ranges, "sine").expect("valid audio");
    assert!(louder.arousal > r.arousal);
    assert_eq!(louder.ranges.rms, FeatureRange::new(0.0, 0.05));
}

#[test]
fn variants_are_ordered_on_recorded_speech() {
    for name in ["turn_left_speed_up.wav", "pull_over.wav"] {
        let clip = read_wav_file(
            &common::fixture(&format!("tools/{name}")),
            &AudioLimits::default(),
        )
        .expect("committed fixture");
        let ranges = ArousalRanges::default();
        let score = |samples: &[f32]| {
            acoustic_arousal(samples, clip.sample_rate_hz, &ranges, name).expect("valid audio")
        };
        let original = score(&clip.samples);
        let variant = |e: Emotion| {
            let params = VariantParams::for_emotion(e).expect("urgent and hesitant have variants");
            make_variant(&clip.samples, clip.sample_rate_hz, params).expect("valid audio")
        };
        let (urgent, hesitant) = (variant(Emotion::Urgent), variant(Emotion::Hesitant));
        let (u, h) = (score(&urgent.samples), score(&hesitant.samples));
        eprintln!(
            "{name}: hesitant {:.3} < original {:.3} < urgent {:.3}",
            h.arousal, original.arousal, u.arousal
        );
        assert!(
            u.arousal > original.arousal,
            "{name}: urgent {u:?} vs {original:?}"
        );
        assert!(
            h.arousal < original.arousal,
            "{name}: hesitant {h:?} vs {original:?}"
        );
        // Tempo and pitch change independently: the length follows the tempo, F0 the semitones.
        let len = clip.samples.len() as f64;
        for (v, report) in [(&urgent, &u), (&hesitant, &h)] {
            let expected_len = len / v.params.tempo;
            assert!((v.samples.len() as f64 - expected_len).abs() / expected_len < 0.01);
            let ratio = report.f0_hz / original.f0_hz;
            let expected = 2f64.powf(v.params.semitones / 12.0);
            assert!(
                (ratio / expected - 1.0).abs() < 0.03,
                "{name}: F0 ratio {ratio} vs {expected}"
            );
        }
    }
}
