//! `echovla audio-features --audio F [--model DIR] [--dump F]`: decode → 16 kHz → log-mel
//! (→ audio encoder with a model), printing frames, tokens and duration.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::Args;

use super::common::ModelArgs;
use crate::audio::mel::{FeatureExtractorConfig, Features, LogMelSpectrogram};
use crate::audio::wav::{decode_pcm, read_wav_file, AudioClip, AudioLimits, PcmFormat};
use crate::config::load_processor_sections;
use crate::dump::Dump;
use crate::model::audio_encoder::{output_len, AudioEncoder};
use crate::model::audio_stream::{ClampPolicy, StreamingAudioEncoder};
use crate::weights::Checkpoint;

#[derive(Debug, Args)]
pub struct AudioFeaturesArgs {
    /// WAV file (PCM 8/16/24/32-bit or 32-bit float, any channel count), or raw PCM with --pcm.
    #[arg(long)]
    pub audio: PathBuf,
    /// Read --audio as headerless little-endian PCM: s16le or f32le (needs --rate).
    #[arg(long)]
    pub pcm: Option<PcmFormat>,
    /// Sample rate of raw PCM input, in Hz.
    #[arg(long, requires = "pcm")]
    pub rate: Option<u32>,
    /// Interleaved channels of raw PCM input.
    #[arg(long, default_value_t = 1, requires = "pcm")]
    pub channels: u16,
    /// Longest accepted clip, in seconds.
    #[arg(long, default_value_t = 120.0)]
    pub max_duration_s: f64,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Encode chunk by chunk as if the samples arrived in 100 ms pieces (needs --model).
    #[arg(long, requires = "model")]
    pub stream: bool,
    /// Write `input_features`, `feature_attention_mask` and, with a model, `audio_embeds`.
    #[arg(long)]
    pub dump: Option<PathBuf>,
}

pub fn run(args: AudioFeaturesArgs) -> anyhow::Result<()> {
    let limits = AudioLimits {
        max_duration_s: args.max_duration_s,
        ..AudioLimits::default()
    };
    let clip = load_clip(&args, &limits)?;
    let device = args.model.device()?;
    let (checkpoint, feature_cfg) = match &args.model.model {
        Some(model) => {
            let ckpt = Checkpoint::open(model, &device, &args.model.load_options()?)?;
            let sections = load_processor_sections(&ckpt.dir)?;
            let origin = ckpt.dir.display().to_string();
            let cfg = FeatureExtractorConfig::from_section(&sections.feature_extractor, &origin)?;
            (Some(ckpt), cfg)
        }
        None => (None, FeatureExtractorConfig::omni()),
    };
    let mel = Arc::new(LogMelSpectrogram::new(feature_cfg));
    let encoder = match &checkpoint {
        Some(ckpt) => {
            let audio_cfg = &ckpt.config.thinker.audio_config;
            anyhow::ensure!(
                audio_cfg.num_mel_bins == mel.config().feature_size,
                "{}: audio_config.num_mel_bins {} differs from the feature extractor's feature_size {}",
                ckpt.dir.display(),
                audio_cfg.num_mel_bins,
                mel.config().feature_size
            );
            let enc = AudioEncoder::new(audio_cfg, ckpt.var_builder().pp("audio_tower"))?;
            ckpt.finish_loading()?;
            Some(Arc::new(enc))
        }
        None => None,
    };

    let started = Instant::now();
    let (features, embeds) = match (&encoder, args.stream) {
        (Some(enc), true) => {
            let mut stream = StreamingAudioEncoder::new(
                enc.clone(),
                mel.clone(),
                clip.sample_rate_hz,
                ClampPolicy::Exact,
            )?;
            let piece = (clip.sample_rate_hz / 10).max(1) as usize;
            for samples in clip.samples.chunks(piece) {
                stream.push(samples)?;
            }
            let out = stream.finish()?;
            let s = out.stats;
            println!(
                "stream: {} chunks encoded early, {} at finish, {} re-encoded for the final log-mel max",
                s.chunks_early, s.chunks_at_finish, s.chunks_reencoded
            );
            (out.features, Some(out.embeds))
        }
        _ => {
            let features = mel
                .clip_features(&clip)
                .with_context(|| format!("features of {}", args.audio.display()))?;
            let embeds = match &encoder {
                Some(enc) => Some(enc.forward(&features.to_tensor(enc.device())?)?),
                None => None,
            };
            (features, embeds)
        }
    };
    let elapsed_ms = started.elapsed().as_secs_f64() * 1e3;
    report(&clip, &features, embeds.as_ref(), elapsed_ms)?;
    if let Some(path) = &args.dump {
        let mut dump = Dump::new();
        dump.put_f32(
            "input_features",
            &features.to_tensor(&candle_core::Device::Cpu)?,
        )?;
        dump.put_i64(
            "feature_attention_mask",
            &features.attention_mask(),
            &[features.padded_frames],
        )?;
        if let Some(e) = &embeds {
            dump.put_f32("audio_embeds", e)?;
        }
        dump.save(path)?;
        println!("dump: {} ({})", path.display(), dump.names().join(", "));
    }
    Ok(())
}

fn load_clip(args: &AudioFeaturesArgs, limits: &AudioLimits) -> anyhow::Result<AudioClip> {
    match args.pcm {
        None => Ok(read_wav_file(&args.audio, limits)?),
        Some(format) => {
            let rate = args
                .rate
                .context("--pcm needs --rate (the sample rate in Hz)")?;
            let bytes = std::fs::read(&args.audio)
                .with_context(|| format!("cannot read {}", args.audio.display()))?;
            let origin = args.audio.display().to_string();
            Ok(decode_pcm(
                &bytes,
                format,
                rate,
                args.channels,
                &origin,
                limits,
            )?)
        }
    }
}

fn report(
    clip: &AudioClip,
    features: &Features,
    embeds: Option<&candle_core::Tensor>,
    elapsed_ms: f64,
) -> anyhow::Result<()> {
    println!(
        "audio: {:.3} s at {} Hz ({} samples)",
        clip.duration_s(),
        clip.sample_rate_hz,
        clip.samples.len()
    );
    println!(
        "features: {} mel bins × {} frames (of {} padded), log-mel max {:.4}",
        features.n_mels, features.n_frames, features.padded_frames, features.log_max
    );
    match embeds {
        Some(e) => {
            let (tokens, dim) = e.dims2()?;
            println!("audio_embeds: {tokens} tokens × {dim}");
        }
        None => println!("tokens: {}", output_len(features.n_frames)),
    }
    println!("time: {elapsed_ms:.1} ms");
    Ok(())
}
