//! The measurements behind docs/arousal.md: how the two tempo estimators follow a time stretch, and
//! the arousal of each command's hesitant, original and urgent variants.
//!
//! ```sh
//! cargo run --release --example arousal_study                 # the committed test commands
//! cargo run --release --example arousal_study -- a.wav b.wav   # any 16 kHz mono WAVs
//! ```

use std::path::{Path, PathBuf};

use anyhow::Context;
use echovla::audio::arousal::{acoustic_arousal, arousal_from_features, ArousalRanges};
use echovla::audio::augment::{make_variant, VariantParams};
use echovla::audio::onset::{estimate_tempo, TempoConfig};
use echovla::audio::speech_rate::{speech_rate, SpeechRateConfig};
use echovla::audio::stretch::{change_tempo_and_pitch, WsolaConfig};
use echovla::audio::wav::{read_wav_file, AudioLimits};
use echovla::plan::Emotion;

/// Stretch factors 0.70, 0.72, …, 1.40.
fn stretches() -> impl Iterator<Item = f64> {
    (0..=35).map(|i| 0.7 + 0.02 * i as f64)
}

fn syllable_bpm(x: &[f32], sr: u32) -> f64 {
    speech_rate(x, sr, &SpeechRateConfig::default())
        .tempo_bpm()
        .unwrap_or(0.0)
}

fn onset_bpm(x: &[f32], sr: u32) -> f64 {
    estimate_tempo(x, sr, &TempoConfig::default()).unwrap_or(0.0)
}

/// Min and max of measured/expected tempo ratio over the stretches, and how many are within ±20 %.
fn follow(x: &[f32], sr: u32, bpm: fn(&[f32], u32) -> f64) -> (f64, f64, usize, usize) {
    let base = bpm(x, sr);
    let (mut lo, mut hi, mut ok, mut n) = (f64::INFINITY, 0.0f64, 0, 0);
    for r in stretches() {
        let y = change_tempo_and_pitch(x, sr, r, 1.0, &WsolaConfig::default());
        let q = bpm(&y, sr) / base / r;
        lo = lo.min(q);
        hi = hi.max(q);
        ok += usize::from((q - 1.0).abs() <= 0.2);
        n += 1;
    }
    (lo, hi, ok, n)
}

fn commands() -> anyhow::Result<Vec<PathBuf>> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tools");
    let mut files = Vec::new();
    for dir in [root.clone(), root.join("commands")] {
        for entry in std::fs::read_dir(&dir).with_context(|| format!("{}", dir.display()))? {
            let path = entry?.path();
            if path.extension().is_some_and(|e| e == "wav") {
                files.push(path);
            }
        }
    }
    files.sort();
    Ok(files)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    let files = if args.is_empty() { commands()? } else { args };
    let ranges = ArousalRanges::default();
    println!("## Tempo under a time stretch by r = 0.70 … 1.40 (measured / (r · original))\n");
    println!(
        "| command | syllable rate: range | within ±20 % | onset tracker: range | within ±20 % |"
    );
    println!("|---|---|---|---|---|");
    let mut rows = Vec::new();
    for path in &files {
        let clip = read_wav_file(path, &AudioLimits::default())?;
        let (x, sr) = (&clip.samples, clip.sample_rate_hz);
        let name = path
            .file_stem()
            .map_or_else(String::new, |s| s.to_string_lossy().into_owned());
        let (slo, shi, sok, n) = follow(x, sr, syllable_bpm);
        let (olo, ohi, ook, _) = follow(x, sr, onset_bpm);
        println!("| {name} | {slo:.2} … {shi:.2} | {sok}/{n} | {olo:.2} … {ohi:.2} | {ook}/{n} |");
        let score = |s: &[f32]| acoustic_arousal(s, sr, &ranges, &name);
        let variant = |e: Emotion| -> anyhow::Result<Vec<f32>> {
            Ok(make_variant(x, sr, VariantParams::for_emotion(e)?)?.samples)
        };
        let (h, u) = (variant(Emotion::Hesitant)?, variant(Emotion::Urgent)?);
        let reports = [score(&h)?, score(x)?, score(&u)?];
        // The same variants and features with the onset tracker's tempo as T.
        let before: Vec<(f64, f64)> = [&h[..], &x[..], &u[..]]
            .iter()
            .zip(&reports)
            .map(|(s, r)| {
                let bpm = onset_bpm(s, sr);
                let mut n = r.normalised;
                n.tempo =
                    ranges
                        .tempo_bpm
                        .normalise(if bpm > 0.0 { bpm } else { ranges.tempo_bpm.lo });
                (bpm, arousal_from_features(&n))
            })
            .collect();
        rows.push((name, reports, before));
    }
    println!("\n## Variants (hesitant < original < urgent)\n");
    println!(
        "| command | arousal H / N / U | tempo BPM H / N / U | U/N tempo | ordered | onset tracker: arousal H / N / U | U/N tempo | ordered |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    let (mut ordered, mut in_range, mut old_ordered, mut old_in_range) = (0, 0, 0, 0);
    for (name, [h, n, u], before) in &rows {
        let ratio = u.tempo_bpm / n.tempo_bpm;
        let old_ratio = before[2].0 / before[1].0;
        let ok = h.arousal < n.arousal && n.arousal < u.arousal;
        let old_ok = before[0].1 < before[1].1 && before[1].1 < before[2].1;
        ordered += usize::from(ok);
        in_range += usize::from((1.0..=1.56).contains(&ratio));
        old_ordered += usize::from(old_ok);
        old_in_range += usize::from((1.0..=1.56).contains(&old_ratio));
        println!(
            "| {name} | {:.3} / {:.3} / {:.3} | {:.0} / {:.0} / {:.0} | {ratio:.2} | {} | {:.3} / {:.3} / {:.3} | {old_ratio:.2} | {} |",
            h.arousal, n.arousal, u.arousal, h.tempo_bpm, n.tempo_bpm, u.tempo_bpm,
            if ok { "yes" } else { "**no**" },
            before[0].1, before[1].1, before[2].1,
            if old_ok { "yes" } else { "**no**" },
        );
    }
    let total = rows.len();
    println!(
        "\nsyllable rate: ordered {ordered}/{total}, U/N tempo in 1.0–1.56 {in_range}/{total}; \
         onset tracker: ordered {old_ordered}/{total}, in range {old_in_range}/{total}"
    );
    Ok(())
}
