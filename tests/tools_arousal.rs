//! Acoustic arousal features on synthetic signals; the tempo (syllable rate) of synthetic and
//! espeak-ng speech under time stretching; the ordering of emotional variants on every committed
//! espeak-ng command (tests/fixtures/tools/README.md).

#[allow(unused_imports)] // tests/common re-exports helpers this test does not use
mod common;

use echovla::audio::arousal::{
    acoustic_arousal, arousal_from_features, ArousalRanges, ArousalReport, FeatureRange,
};
use echovla::audio::augment::{make_variant, VariantParams};
use echovla::audio::speech_rate::{speech_rate, SpeechRateConfig};
use echovla::audio::stretch::{change_tempo_and_pitch, WsolaConfig};
use echovla::audio::wav::{read_wav_file, AudioLimits};
use echovla::plan::Emotion;
use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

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

/// The committed espeak-ng commands: two in tools/, ten in tools/commands/ (make_commands.sh).
const COMMANDS: [&str; 12] = [
    "turn_left_speed_up",
    "pull_over",
    "commands/change_lane",
    "commands/slow_down_cyclist",
    "commands/second_exit",
    "commands/stop_at_light",
    "commands/follow_car",
    "commands/turn_right_bus_stop",
    "commands/keep_straight",
    "commands/overtake_truck",
    "commands/merge_highway",
    "commands/park_left",
];

fn command(name: &str) -> Vec<f32> {
    let clip = read_wav_file(
        &common::fixture(&format!("tools/{name}.wav")),
        &AudioLimits::default(),
    )
    .expect("committed fixture");
    assert_eq!(clip.sample_rate_hz, SR, "{name}");
    clip.samples
}

fn score(samples: &[f32], origin: &str) -> ArousalReport {
    acoustic_arousal(samples, SR, &ArousalRanges::default(), origin).expect("valid audio")
}

/// Speech-like audio from `seed`: `n` syllables, each an optional unvoiced onset (a noise burst) and
/// a voiced nucleus (a harmonic tone with a falling F0 under a smooth envelope), with short gaps
/// and now and then a pause; 150 ms of silence on either side. Returns the samples, the number of
/// syllables and the time from the first sound to the last.
fn synthetic_speech(seed: u64) -> (Vec<f32>, usize, f64) {
    let mut rng = StdRng::seed_from_u64(seed);
    let n = rng.random_range(5..=12);
    let f0_start = rng.random_range(100.0..220.0);
    let mut x = vec![0.0f32; (0.15 * SR as f64) as usize];
    for k in 0..n {
        if rng.random_bool(0.6) {
            let len = (rng.random_range(0.03..0.07) * SR as f64) as usize;
            let level = rng.random_range(0.02..0.05);
            x.extend((0..len).map(|_| (level * rng.random_range(-1.0..1.0)) as f32));
        }
        let len = (rng.random_range(0.10..0.20) * SR as f64) as usize;
        let level = rng.random_range(0.2..0.35);
        let f0 = f0_start * (1.0 - 0.2 * k as f64 / n as f64);
        let mut phase = 0.0f64;
        x.extend((0..len).map(|j| {
            phase += 2.0 * std::f64::consts::PI * f0 / SR as f64;
            let envelope = (std::f64::consts::PI * j as f64 / len as f64)
                .sin()
                .powf(0.7);
            let tone: f64 = (1..=8).map(|h| (h as f64 * phase).sin() / h as f64).sum();
            (level * envelope * tone / 2.0) as f32
        }));
        if k + 1 < n {
            let gap = if rng.random_bool(0.15) {
                rng.random_range(0.2..0.35)
            } else {
                rng.random_range(0.02..0.06)
            };
            x.extend(std::iter::repeat_n(0.0, (gap * SR as f64) as usize));
        }
    }
    let sounding_s = x.len() as f64 / SR as f64 - 0.15;
    x.extend(std::iter::repeat_n(0.0, (0.15 * SR as f64) as usize));
    (x, n, sounding_s)
}

fn tempo_bpm(samples: &[f32]) -> f64 {
    speech_rate(samples, SR, &SpeechRateConfig::default())
        .tempo_bpm()
        .expect("speech has syllable nuclei")
}

#[test]
fn tempo_counts_the_syllables_of_synthetic_speech() {
    for seed in 0..8 {
        let (x, n, sounding_s) = synthetic_speech(seed);
        let rate = speech_rate(&x, SR, &SpeechRateConfig::default());
        assert_eq!(rate.nuclei_s.len(), n, "seed {seed}: {:?}", rate.nuclei_s);
        // The speaking span is the sound from the first onset to the last nucleus, within about a
        // window (the intensity threshold sits 25 dB down the envelope's slopes).
        assert!(
            (rate.speaking_s - sounding_s).abs() < 0.06,
            "seed {seed}: {} vs {sounding_s}",
            rate.speaking_s
        );
        // One beat per two syllables: the arousal reports the same tempo.
        let bpm = 60.0 * n as f64 / rate.speaking_s / 2.0;
        let report = score(&x, "synthetic");
        assert!(
            (report.tempo_bpm - bpm).abs() < 1e-9,
            "{} vs {bpm}",
            report.tempo_bpm
        );
    }
}

/// How far the tempo of `x` stretched to go `r` times as fast is from `r` times its tempo.
fn stretched_tempo_ratio(x: &[f32], r: f64) -> f64 {
    let y = change_tempo_and_pitch(x, SR, r, 1.0, &WsolaConfig::default());
    tempo_bpm(&y) / tempo_bpm(x) / r
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn stretching_synthetic_speech_scales_its_tempo(seed in 0u64..1000, r in 0.7f64..=1.4) {
        let (x, _, _) = synthetic_speech(seed);
        let q = stretched_tempo_ratio(&x, r);
        prop_assert!((q - 1.0).abs() <= 0.2, "seed {seed}, r {r}: measured/expected {q}");
    }

    #[test]
    fn stretching_a_command_scales_its_tempo(index in 0usize..COMMANDS.len(), r in 0.7f64..=1.4) {
        let name = COMMANDS[index];
        let q = stretched_tempo_ratio(&command(name), r);
        prop_assert!((q - 1.0).abs() <= 0.2, "{name}, r {r}: measured/expected {q}");
    }
}

#[test]
fn stretching_to_the_ends_of_the_range_scales_the_tempo() {
    // The property test draws r at random; the two ends, where counts are most at risk, always.
    for name in COMMANDS {
        let x = command(name);
        for r in [0.7, 1.4] {
            let q = stretched_tempo_ratio(&x, r);
            eprintln!("{name}: r {r}: measured/expected tempo {q:.3}");
            assert!((q - 1.0).abs() <= 0.2, "{name}, r {r}: {q}");
        }
    }
}

#[test]
fn variants_are_ordered_on_every_command() {
    for name in COMMANDS {
        let x = command(name);
        let original = score(&x, name);
        let variant = |e: Emotion| {
            let params = VariantParams::for_emotion(e).expect("urgent and hesitant have variants");
            make_variant(&x, SR, params).expect("valid audio")
        };
        let (urgent, hesitant) = (variant(Emotion::Urgent), variant(Emotion::Hesitant));
        let (u, h) = (score(&urgent.samples, name), score(&hesitant.samples, name));
        let tempo_ratio = u.tempo_bpm / original.tempo_bpm;
        eprintln!(
            "{name}: arousal hesitant {:.3} < original {:.3} < urgent {:.3}; urgent/original tempo {tempo_ratio:.2}; urgent RMS {:+.2} dB",
            h.arousal, original.arousal, u.arousal, urgent.rms_change_db
        );
        assert!(
            u.arousal > original.arousal,
            "{name}: urgent {u:?} vs {original:?}"
        );
        assert!(
            h.arousal < original.arousal,
            "{name}: hesitant {h:?} vs {original:?}"
        );
        assert!(
            (1.0..=1.56).contains(&tempo_ratio),
            "{name}: urgent/original tempo {tempo_ratio}"
        );
        // Tempo and pitch change independently: the length follows the tempo, F0 the semitones.
        let len = x.len() as f64;
        for (v, report) in [(&urgent, &u), (&hesitant, &h)] {
            let expected_len = len / v.params.tempo;
            assert!((v.samples.len() as f64 - expected_len).abs() / expected_len < 0.01);
            let ratio = report.f0_hz / original.f0_hz;
            let expected = 2f64.powf(v.params.semitones / 12.0);
            assert!(
                (ratio / expected - 1.0).abs() < 0.03,
                "{name}: F0 ratio {ratio} vs {expected}"
            );
            // The energy change is kept: the limiter takes off peaks, not the level.
            assert!(
                (v.rms_change_db - v.params.gain_db).abs() < 1.0,
                "{name}: asked {:+.2} dB, got RMS {:+.2} dB",
                v.params.gain_db,
                v.rms_change_db
            );
        }
    }
}

#[test]
fn augment_reports_what_it_applied() {
    let x = command("pull_over");
    let params = VariantParams::for_emotion(Emotion::Urgent).expect("urgent has a variant");
    let v = make_variant(&x, SR, params).expect("valid audio");
    let line = echovla::cli::augment::describe(&v);
    eprintln!("{line}");
    // pull_over peaks near full scale: the +4 dB is kept and the limiter takes the peaks down.
    assert!(v.limiting_db > 0.5, "{line}");
    assert!(
        line.starts_with("tempo ×1.250, +3.00 semitones, +4.00 dB asked: gain +4.00 dB, limiter −"),
        "{line}"
    );
    assert!(
        line.ends_with(&format!("RMS {:+.2} dB", v.rms_change_db)),
        "{line}"
    );
    assert!(v.rms_change_db > 3.0, "{line}");
}
