//! `echovla augment --audio F --emotion urgent|hesitant --out F [--seed N]`: an emotional variant of
//! a spoken command (same words; tempo, pitch and energy changed), written as a 32-bit float WAV.

use std::path::PathBuf;

use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::audio::arousal::{acoustic_arousal, ArousalRanges};
use crate::audio::augment::{make_variant, Variant, VariantParams};
use crate::audio::wav::{read_wav_file, write_wav_f32, AudioClip, AudioLimits};
use crate::plan::Emotion;

#[derive(Debug, clap::Args)]
pub struct AugmentArgs {
    /// The spoken command (WAV).
    #[arg(long)]
    pub audio: PathBuf,
    /// urgent (default 1.25× tempo, +3 semitones, +4 dB) or hesitant (0.8×, −2 semitones, −5 dB).
    #[arg(long)]
    pub emotion: Emotion,
    /// Where the variant goes (32-bit float WAV at the input's sample rate).
    #[arg(long)]
    pub out: PathBuf,
    /// Jitter the default changes by up to ±--jitter of their size, from this seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Relative size of the seeded jitter.
    #[arg(long, default_value_t = 0.15)]
    pub jitter: f64,
    /// Override the tempo factor (> 1 faster).
    #[arg(long)]
    pub tempo: Option<f64>,
    /// Override the pitch shift in semitones.
    #[arg(long, allow_hyphen_values = true)]
    pub semitones: Option<f64>,
    /// Override the energy change in dB.
    #[arg(long, allow_hyphen_values = true)]
    pub gain_db: Option<f64>,
}

pub fn run(args: AugmentArgs) -> anyhow::Result<()> {
    let clip = read_wav_file(&args.audio, &AudioLimits::default())?;
    let mut params = VariantParams::for_emotion(args.emotion)?;
    if let Some(seed) = args.seed {
        params = params.jittered(&mut StdRng::seed_from_u64(seed), args.jitter);
    }
    params.tempo = args.tempo.unwrap_or(params.tempo);
    params.semitones = args.semitones.unwrap_or(params.semitones);
    params.gain_db = args.gain_db.unwrap_or(params.gain_db);
    let variant = make_variant(&clip.samples, clip.sample_rate_hz, params)?;
    let out = AudioClip {
        samples: variant.samples.clone(),
        sample_rate_hz: clip.sample_rate_hz,
    };
    write_wav_f32(&args.out, &out)?;
    let ranges = ArousalRanges::default();
    let before = acoustic_arousal(&clip.samples, clip.sample_rate_hz, &ranges, "input")?;
    let after = acoustic_arousal(&out.samples, out.sample_rate_hz, &ranges, "variant")?;
    eprintln!(
        "{}: {}; acoustic arousal {:.3} → {:.3}",
        args.out.display(),
        describe(&variant),
        before.arousal,
        after.arousal
    );
    Ok(())
}

/// What a variant asked for and what it got, e.g. "tempo ×1.250, +3.00 semitones, +4.00 dB asked:
/// gain +4.00 dB, limiter −2.1 dB on 3.4 % of samples (by 0.1 dB or more), RMS +3.62 dB".
pub fn describe(v: &Variant) -> String {
    let p = &v.params;
    let limiting = if v.limiting_db > 0.0 {
        format!(
            "limiter −{:.1} dB on {:.1} % of samples",
            v.limiting_db,
            100.0 * v.limited_fraction
        )
    } else {
        "no limiting".to_string()
    };
    format!(
        "tempo ×{:.3}, {:+.2} semitones, {:+.2} dB asked: gain {:+.2} dB, {limiting}, RMS {:+.2} dB",
        p.tempo, p.semitones, p.gain_db, v.applied_gain_db, v.rms_change_db
    )
}
