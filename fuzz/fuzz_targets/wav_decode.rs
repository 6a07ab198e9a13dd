//! WAV bytes as a request part: decoded under the server's default audio limits, then resampled to
//! the model's 16 kHz as the pipeline does. Any input must end in a clip or an `AudioError`.
#![no_main]

use echovla::audio::wav::decode_wav_bytes;
use echovla::server::Limits;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // Shorter than the server's 60 s so that one input stays fast; the checks are the same code.
    let mut limits = Limits::default().request_limits().audio;
    limits.max_duration_s = 5.0;
    if let Ok(clip) = decode_wav_bytes(data, "audio", &limits) {
        assert!(clip.samples.iter().all(|s| s.is_finite()));
        assert!(clip.duration_s() <= limits.max_duration_s + 1e-6);
        let _ = echovla::audio::resample::resample(&clip.samples, clip.sample_rate_hz, 16_000);
    }
});
