//! `echovla arousal --audio F [--json]`: the paper's acoustic arousal of a WAV file and its features.

use std::path::PathBuf;

use anyhow::Context;

use crate::audio::arousal::{acoustic_arousal, ArousalRanges, ArousalReport, FeatureRange};
use crate::audio::speech_rate::SpeechRateConfig;
use crate::audio::wav::{read_wav_file, AudioLimits};

#[derive(Debug, clap::Args)]
pub struct ArousalArgs {
    /// WAV file (any PCM/float format, down-mixed to mono).
    #[arg(long)]
    pub audio: PathBuf,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Normalisation range of the mean RMS energy, `LO,HI` (default 0,0.2).
    #[arg(long, value_parser = parse_range)]
    pub rms_range: Option<FeatureRange>,
    /// Normalisation range of F0 in Hz (default 60,400).
    #[arg(long, value_parser = parse_range)]
    pub f0_range: Option<FeatureRange>,
    /// Normalisation range of the tempo in BPM: the speaking rate, one beat per two syllable
    /// nuclei (default 60,200).
    #[arg(long, value_parser = parse_range)]
    pub tempo_range: Option<FeatureRange>,
    /// Normalisation range of the spectral centroid in Hz (default 0,4000).
    #[arg(long, value_parser = parse_range)]
    pub centroid_range: Option<FeatureRange>,
}

/// `LO,HI` → a range (checked for order when the report is computed).
pub fn parse_range(s: &str) -> Result<FeatureRange, String> {
    let (lo, hi) = s
        .split_once(',')
        .ok_or_else(|| format!("{s:?}: expected LO,HI"))?;
    let num = |v: &str| {
        v.trim()
            .parse::<f64>()
            .map_err(|e| format!("{s:?}: {v:?} is not a number ({e})"))
    };
    Ok(FeatureRange::new(num(lo)?, num(hi)?))
}

impl ArousalArgs {
    pub fn ranges(&self) -> ArousalRanges {
        let d = ArousalRanges::default();
        ArousalRanges {
            rms: self.rms_range.unwrap_or(d.rms),
            f0_hz: self.f0_range.unwrap_or(d.f0_hz),
            tempo_bpm: self.tempo_range.unwrap_or(d.tempo_bpm),
            centroid_hz: self.centroid_range.unwrap_or(d.centroid_hz),
        }
    }
}

pub fn run(args: ArousalArgs) -> anyhow::Result<()> {
    let clip = read_wav_file(&args.audio, &AudioLimits::default())?;
    let origin = args.audio.display().to_string();
    let report = acoustic_arousal(&clip.samples, clip.sample_rate_hz, &args.ranges(), &origin)?;
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).context("serialising the arousal report")?
        );
    } else {
        print!("{}", describe(&report));
    }
    Ok(())
}

/// The human-readable report.
pub fn describe(r: &ArousalReport) -> String {
    let n = &r.normalised;
    format!(
        "acoustic arousal: {:.3}\n  mean RMS energy:   {:.4} (normalised {:.3})\n  F0:                {:.1} Hz, {:.0}% of frames voiced (normalised {:.3})\n  tempo:             {:.1} BPM, {:.2} syllables/s (normalised {:.3})\n  spectral centroid: {:.0} Hz (normalised {:.3})\n",
        r.arousal,
        r.rms_energy,
        n.rms,
        r.f0_hz,
        100.0 * r.voiced_fraction,
        n.f0,
        r.tempo_bpm,
        r.tempo_bpm / 60.0 * SpeechRateConfig::default().syllables_per_beat,
        n.tempo,
        r.spectral_centroid_hz,
        n.centroid
    )
}
