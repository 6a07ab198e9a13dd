//! Media decoding and preprocessing for one prompt: every audio (standalone or a video's track)
//! decoded, resampled to the feature extractor's rate and turned into log-mel frames; images and frame
//! sequences resized and patchified — all in order of appearance, with the placeholder counts the
//! prompt expansion needs.

use crate::audio::mel::{Features, LogMelSpectrogram};
use crate::audio::resample::resample;
use crate::audio::wav::{decode_pcm, decode_wav_bytes, AudioClip, AudioLimits};
use crate::model::audio_encoder::output_len;
use crate::prompt::conversation::Part;
use crate::prompt::placeholders::{PlaceholderCounts, VideoTokens};
use crate::vision::{
    decode_image, DecodeLimits, ImageProcessor, PixelBounds, VideoInput, VideoProcessor,
    VisionInput,
};

use super::request::{AudioInput, Conversation, EncodedMedia, MediaInput, RequestOptions};
use super::PipelineError;

/// What a request may carry. The server builds these from its own limits (`server::Limits`), so
/// that what validation let through is what the pipeline accepts.
#[derive(Debug, Clone, PartialEq)]
pub struct RequestLimits {
    /// Per clip (duration, rates, channels).
    pub audio: AudioLimits,
    /// All audio of one request together (clips and video tracks), in seconds.
    pub max_total_audio_s: f64,
    pub image: DecodeLimits,
    pub max_frames: usize,
    pub max_images: usize,
    /// Prompt plus new tokens; `None`: the model's `max_position_embeddings`.
    pub max_context_tokens: Option<usize>,
}

impl Default for RequestLimits {
    fn default() -> Self {
        Self {
            audio: AudioLimits::default(),
            max_total_audio_s: AudioLimits::default().max_duration_s,
            image: DecodeLimits::default(),
            max_frames: 64,
            max_images: 16,
            max_context_tokens: None,
        }
    }
}

/// The checkpoint's processors (feature extractor, image and video processors).
#[derive(Clone)]
pub struct Processors {
    pub mel: LogMelSpectrogram,
    pub image: ImageProcessor,
    pub video: VideoProcessor,
}

impl Processors {
    /// From a checkpoint's `preprocessor_config.json` / `processor_config.json` (class defaults otherwise).
    pub fn from_model_dir(dir: &std::path::Path) -> Result<Self, PipelineError> {
        let sections =
            crate::config::load_processor_sections(dir).map_err(|e| PipelineError::File {
                path: dir.to_path_buf(),
                message: e.to_string(),
            })?;
        let mel_cfg = crate::audio::mel::FeatureExtractorConfig::from_section(
            &sections.feature_extractor,
            &dir.display().to_string(),
        )?;
        Ok(Self {
            mel: LogMelSpectrogram::new(mel_cfg),
            image: ImageProcessor::from_model_dir(dir)?,
            video: VideoProcessor::from_model_dir(dir)?,
        })
    }
}

/// The preprocessed media of one prompt.
#[derive(Debug, Clone, Default)]
pub struct PreparedMedia {
    /// All audios in order of appearance (a video's track at its video's place).
    pub audios: Vec<Features>,
    pub images: Option<VisionInput>,
    pub videos: Vec<VideoInput>,
    pub counts: PlaceholderCounts,
    pub use_audio_in_video: bool,
}

/// Decodes and preprocesses every media part of `conversation`.
pub fn prepare(
    conversation: &Conversation,
    processors: &Processors,
    limits: &RequestLimits,
    opts: &RequestOptions,
) -> Result<PreparedMedia, PipelineError> {
    let mut out = PreparedMedia::default();
    let image_bounds = PixelBounds {
        min_pixels: opts.min_pixels,
        max_pixels: opts.max_pixels,
    };
    let video_bounds = PixelBounds {
        min_pixels: opts.video_min_pixels,
        max_pixels: opts.video_max_pixels,
    };
    let merge = processors.image.merge_size();
    let (mut n_images, mut n_frames) = (0usize, 0usize);
    let (mut with_track, mut without_track) = (0usize, 0usize);
    for part in conversation.iter().flat_map(|m| &m.parts) {
        match part {
            Part::Text(_) => {}
            Part::Image(MediaInput::Image(media)) => {
                n_images += 1;
                if n_images > limits.max_images {
                    return Err(PipelineError::LimitExceeded(format!(
                        "more than {} images in one request (max_images)",
                        limits.max_images
                    )));
                }
                let image = decode_image(&media.bytes, &media.origin, &limits.image)?;
                let input = processors
                    .image
                    .preprocess(&image, image_bounds, &media.origin)?;
                out.counts.image_tokens.extend(input.token_counts(merge));
                match &mut out.images {
                    Some(all) => all.append(input),
                    None => out.images = Some(input),
                }
            }
            Part::Audio(MediaInput::Audio(audio)) => {
                let features = audio_features(audio, processors, limits)?;
                out.counts.audio_tokens.push(output_len(features.n_frames));
                out.audios.push(features);
            }
            Part::Video(MediaInput::Video {
                frames,
                fps,
                audio_track,
            }) => {
                n_frames += frames.len();
                if n_frames > limits.max_frames {
                    return Err(PipelineError::LimitExceeded(format!(
                        "more than {} frames in one request (max_frames)",
                        limits.max_frames
                    )));
                }
                let decoded = frames
                    .iter()
                    .map(|f| decode_image(&f.bytes, &f.origin, &limits.image))
                    .collect::<Result<Vec<_>, _>>()?;
                let origin = frames.first().map(|f| f.origin.as_str()).unwrap_or("video");
                let video = processors
                    .video
                    .preprocess(&decoded, *fps, video_bounds, origin)?;
                let grid = video.input.grid_thw[0];
                let track = match audio_track {
                    Some(track) => {
                        with_track += 1;
                        let features = audio_features(track, processors, limits)?;
                        let tokens = output_len(features.n_frames);
                        out.audios.push(features);
                        Some(tokens)
                    }
                    None => {
                        without_track += 1;
                        None
                    }
                };
                out.counts.videos.push(VideoTokens {
                    steps: grid[0],
                    tokens_per_step: grid[1] * grid[2] / (merge * merge),
                    second_per_grid: video.second_per_grid,
                    audio_track_tokens: track,
                });
                out.videos.push(video);
            }
            other => {
                return Err(PipelineError::InvalidRequest(format!(
                    "a {:?} part carries the wrong kind of media",
                    other.kind()
                )))
            }
        }
    }
    let rate = processors.mel.config().sampling_rate as f64;
    let hop = processors.mel.config().hop_length as f64;
    let total_audio_s: f64 = out
        .audios
        .iter()
        .map(|f| f.n_frames as f64 * hop / rate)
        .sum();
    if total_audio_s > limits.max_total_audio_s {
        return Err(PipelineError::LimitExceeded(format!(
            "{total_audio_s:.1} s of audio in one request exceeds the limit of {:.1} s (max_audio_s)",
            limits.max_total_audio_s
        )));
    }
    if with_track > 0 && without_track > 0 {
        // transformers' use_audio_in_video is one flag for the whole prompt.
        return Err(PipelineError::InvalidRequest(
            "either every video carries its audio track or none does".into(),
        ));
    }
    out.use_audio_in_video = with_track > 0;
    Ok(out)
}

/// Decodes, resamples to the extractor's rate and computes the log-mel features of one audio.
pub fn audio_features(
    audio: &AudioInput,
    processors: &Processors,
    limits: &RequestLimits,
) -> Result<Features, PipelineError> {
    let clip = decode_audio(audio, &limits.audio)?;
    let rate = processors.mel.config().sampling_rate;
    let samples = if clip.sample_rate_hz == rate {
        clip.samples
    } else {
        resample(&clip.samples, clip.sample_rate_hz, rate)?
    };
    Ok(processors.mel.features(&samples)?)
}

/// Mono samples at the input's own rate.
pub fn decode_audio(audio: &AudioInput, limits: &AudioLimits) -> Result<AudioClip, PipelineError> {
    Ok(match audio {
        AudioInput::Wav(EncodedMedia { bytes, origin }) => decode_wav_bytes(bytes, origin, limits)?,
        AudioInput::Pcm {
            media,
            format,
            sample_rate_hz,
            channels,
        } => decode_pcm(
            &media.bytes,
            *format,
            *sample_rate_hz,
            *channels,
            &media.origin,
            limits,
        )?,
        AudioInput::Samples(clip) => {
            if clip.samples.is_empty() {
                return Err(PipelineError::InvalidRequest("the audio is empty".into()));
            }
            if clip.duration_s() > limits.max_duration_s {
                return Err(PipelineError::InvalidRequest(format!(
                    "{:.1} s of audio exceeds the limit of {:.1} s",
                    clip.duration_s(),
                    limits.max_duration_s
                )));
            }
            clip.clone()
        }
    })
}
