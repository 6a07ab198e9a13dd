//! Where the time of one request went.

use serde::Serialize;

#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Timings {
    /// File decode, resampling, log-mel, image resize/patchify.
    pub preprocess_ms: f64,
    pub audio_encoder_ms: f64,
    pub vision_encoder_ms: f64,
    /// Decoder prefill only.
    pub prefill_ms: f64,
    /// Prompt tokens restored from the prefix cache instead of prefilled.
    pub prefix_cached_tokens: usize,
    /// From the start of the request to the first generated token, everything included.
    pub ttft_ms: f64,
    pub decode_tokens_per_s: f64,
    pub total_ms: f64,
}
