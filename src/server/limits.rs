//! Every size a request may reach; all configurable from `echovla serve`'s flags.

use std::time::Duration;

#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Largest request body (multipart or JSON, base64 included).
    pub max_body_bytes: usize,
    /// Longest audio clip, in seconds.
    pub max_audio_s: f64,
    /// Largest image or frame, width × height.
    pub max_image_pixels: u64,
    /// Most frames in one request.
    pub max_frames: usize,
    /// Cap on a request's `max_new_tokens` (or `max_tokens`).
    pub max_new_tokens: usize,
    /// Used when a request names none.
    pub default_max_new_tokens: usize,
    /// Longest text (prompt, system prompt, all chat messages together), in bytes.
    pub max_text_bytes: usize,
    /// Requests still unfinished after this are cancelled (a request may ask for less).
    pub request_timeout: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_body_bytes: 32 * 1024 * 1024,
            max_audio_s: 60.0,
            max_image_pixels: 4096 * 4096,
            max_frames: 16,
            max_new_tokens: 1024,
            default_max_new_tokens: 512,
            max_text_bytes: 64 * 1024,
            request_timeout: Duration::from_secs(300),
        }
    }
}
