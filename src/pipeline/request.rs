//! What a request hands the pipeline: media as received (encoded bytes, with a name for errors), in
//! the caller's order, plus generation options. Decoding happens in the pipeline's
//! [`Preprocessor`](super::Preprocessor) so that every front end (CLI, HTTP, WebSocket) shares one
//! path and one set of limits.

use crate::audio::wav::{AudioClip, PcmFormat};
use crate::plan::ego::EgoState;
use crate::plan::timing::InputTimes;
use crate::prompt::conversation::{Message, PartKind};

use super::GenerateOptions;

/// Encoded bytes of one file or request part.
#[derive(Debug, Clone, PartialEq)]
pub struct EncodedMedia {
    pub bytes: Vec<u8>,
    /// File name or request part, for error messages.
    pub origin: String,
}

#[derive(Debug, Clone, PartialEq)]
pub enum AudioInput {
    /// A WAV file.
    Wav(EncodedMedia),
    /// Raw little-endian PCM.
    Pcm {
        media: EncodedMedia,
        format: PcmFormat,
        sample_rate_hz: u32,
        channels: u16,
    },
    /// Already decoded (mono, any rate).
    Samples(AudioClip),
}

/// A media part of a conversation.
#[derive(Debug, Clone, PartialEq)]
pub enum MediaInput {
    Image(EncodedMedia),
    Audio(AudioInput),
    /// Camera frames at `fps`; `audio_track` is sound that belongs to them (audio-in-video).
    Video {
        frames: Vec<EncodedMedia>,
        fps: f64,
        audio_track: Option<AudioInput>,
    },
}

/// A conversation whose media parts carry their data.
pub type Conversation = Vec<Message<MediaInput>>;

/// Per-request options beyond sampling.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RequestOptions {
    pub generate: GenerateOptions,
    /// Enforce the canonical CoT format on the token stream; `None`: the model's default (on for the
    /// random-weight demo model, whose unconstrained text is noise; off otherwise).
    pub constrain_cot: Option<bool>,
    /// Image detail overrides (pixels after resizing).
    pub min_pixels: Option<usize>,
    pub max_pixels: Option<usize>,
    /// Frame detail overrides for videos.
    pub video_min_pixels: Option<usize>,
    pub video_max_pixels: Option<usize>,
}

/// A driving request: a camera image or frames, a spoken command, optional text.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlanRequest {
    pub image: Option<EncodedMedia>,
    /// Frames of a camera stream (used instead of `image`), at `fps`.
    pub frames: Vec<EncodedMedia>,
    pub fps: Option<f64>,
    pub audio: Option<AudioInput>,
    /// Text of the user turn; the model's default driving prompt when absent.
    pub prompt: Option<String>,
    /// System prompt; the model's default driving system prompt when absent.
    pub system: Option<String>,
    /// Order of the user turn's parts; image (or video), audio, text by default.
    pub order: Option<Vec<PartKind>>,
    pub options: RequestOptions,
    /// The ego state (rendered into the user text) and timestamps.
    pub inputs: PlanInputs,
}

/// What a plan is made from besides media and text: echoed in the plan, and the start of its
/// kinematic check.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlanInputs {
    /// The car's state at the frame (validated).
    pub ego: Option<EgoState>,
    /// The inputs' timestamps, echoed in `plan.timing`.
    pub times: InputTimes,
}

/// Reads the files a conversation file refers to.
pub fn read_conversation_media(
    messages: Vec<Message<crate::prompt::conversation_file::MediaSource>>,
) -> Result<Conversation, super::PipelineError> {
    use crate::prompt::conversation::Part;
    use crate::prompt::conversation_file::MediaSource;
    let read = |path: &std::path::Path| -> Result<EncodedMedia, super::PipelineError> {
        let bytes = std::fs::read(path).map_err(|e| super::PipelineError::File {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Ok(EncodedMedia {
            bytes,
            origin: path.display().to_string(),
        })
    };
    messages
        .into_iter()
        .map(|m| {
            let parts = m
                .parts
                .into_iter()
                .map(|p| {
                    Ok(match p {
                        Part::Text(t) => Part::Text(t),
                        Part::Image(MediaSource::Image(path)) => {
                            Part::Image(MediaInput::Image(read(&path)?))
                        }
                        Part::Audio(MediaSource::Audio(path)) => {
                            Part::Audio(MediaInput::Audio(AudioInput::Wav(read(&path)?)))
                        }
                        Part::Video(MediaSource::Video {
                            frames,
                            fps,
                            audio_track,
                        }) => Part::Video(MediaInput::Video {
                            frames: frames.iter().map(|f| read(f)).collect::<Result<_, _>>()?,
                            fps: fps.unwrap_or(crate::vision::video::DEFAULT_FPS),
                            audio_track: audio_track
                                .map(|t| read(&t).map(AudioInput::Wav))
                                .transpose()?,
                        }),
                        other => {
                            return Err(super::PipelineError::InvalidRequest(format!(
                                "a {:?} part refers to the wrong kind of media",
                                other.kind()
                            )))
                        }
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
            Ok(Message {
                role: m.role,
                parts,
            })
        })
        .collect()
}
