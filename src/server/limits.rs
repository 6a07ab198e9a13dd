//! Every size and time a request or a connection may reach; all configurable from `echovla serve`'s
//! flags. The pipeline's own limits are derived from these ([`Limits::request_limits`]), so what
//! validation lets through is what the model thread accepts.

use std::time::Duration;

use crate::audio::wav::AudioLimits;
use crate::pipeline::RequestLimits;
use crate::vision::DecodeLimits;

#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Largest request body (multipart or JSON, base64 included).
    pub max_body_bytes: usize,
    /// All audio of one request together (every clip), in seconds.
    pub max_audio_s: f64,
    /// Largest image or frame, width × height (checked from the header, before decoding).
    pub max_image_pixels: u64,
    /// Largest width or height of an image or frame.
    pub max_image_side: u32,
    /// Largest `min_pixels` / `max_pixels` (and `video_*`) a request may ask the resize for: the
    /// size an image is resized to, and so its vision tokens.
    pub max_resized_pixels: u64,
    /// Most frames (or chat images) in one request.
    pub max_frames: usize,
    /// Cap on a request's `max_new_tokens` (or `max_tokens`).
    pub max_new_tokens: usize,
    /// Used when a request names none.
    pub default_max_new_tokens: usize,
    /// Longest text (prompt, system prompt, all chat messages together), in bytes.
    pub max_text_bytes: usize,
    /// Prompt tokens (after templating, media placeholders included) plus `max_new_tokens`; `None`:
    /// the model's `max_position_embeddings`. Larger values are capped at that.
    pub max_context_tokens: Option<usize>,
    /// Requests still unfinished after this are cancelled; a request's `timeout_s` may only be shorter.
    pub request_timeout: Duration,
    /// A connection must send a complete request head within this long of opening or of its previous
    /// response (idle keep-alive connections are closed after it too).
    pub header_timeout: Duration,
    /// A request body must arrive whole within this long of its head (408 otherwise).
    pub body_timeout: Duration,
    /// Open connections at once; one more is answered 503 and closed.
    pub max_connections: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_body_bytes: 32 * 1024 * 1024,
            max_audio_s: 60.0,
            max_image_pixels: 4096 * 4096,
            max_image_side: 16_384,
            // Qwen2.5-Omni's released processor max_pixels.
            max_resized_pixels: 12_845_056,
            max_frames: 16,
            max_new_tokens: 1024,
            default_max_new_tokens: 512,
            max_text_bytes: 64 * 1024,
            max_context_tokens: None,
            request_timeout: Duration::from_secs(300),
            header_timeout: Duration::from_secs(10),
            body_timeout: Duration::from_secs(60),
            max_connections: 512,
        }
    }
}

impl Limits {
    /// The same limits as the pipeline checks them.
    pub fn request_limits(&self) -> RequestLimits {
        let decode = DecodeLimits::default();
        RequestLimits {
            audio: AudioLimits {
                max_duration_s: self.max_audio_s,
                ..AudioLimits::default()
            },
            max_total_audio_s: self.max_audio_s,
            image: DecodeLimits {
                max_side: self.max_image_side,
                max_pixels: self.max_image_pixels,
                max_alloc_bytes: decode.max_alloc_bytes.max(self.max_image_pixels * 4),
            },
            max_frames: self.max_frames,
            max_images: self.max_frames,
            max_context_tokens: self.max_context_tokens,
        }
    }
}
