//! Audio: decoding (WAV, raw PCM), resampling to 16 kHz, the Whisper log-mel front end, and the
//! paper's acoustic tools (arousal, emotional variants).

pub mod arousal;
pub mod augment;
pub mod limiter;
pub mod mel;
pub mod onset;
pub mod pitch;
pub mod resample;
pub mod speech_rate;
pub mod stft;
pub mod stretch;
pub mod wav;
