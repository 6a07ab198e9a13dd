//! Malformed and limit-breaking audio input: each case must give an error that names the problem,
//! never a panic or a huge allocation.

use echovla::audio::wav::{
    decode_pcm, decode_wav_bytes, read_wav_file, AudioError, AudioLimits, PcmFormat,
};

/// A canonical 44-byte-header WAV with the given fmt fields, `data_len` in the header and `data`.
fn wav(
    format_tag: u16,
    channels: u16,
    rate: u32,
    bits: u16,
    data_len: u32,
    data: &[u8],
) -> Vec<u8> {
    let block_align = channels.wrapping_mul(bits.div_ceil(8));
    let mut b = Vec::new();
    b.extend_from_slice(b"RIFF");
    b.extend_from_slice(&(36 + data.len() as u32).to_le_bytes());
    b.extend_from_slice(b"WAVEfmt ");
    b.extend_from_slice(&16u32.to_le_bytes());
    b.extend_from_slice(&format_tag.to_le_bytes());
    b.extend_from_slice(&channels.to_le_bytes());
    b.extend_from_slice(&rate.to_le_bytes());
    b.extend_from_slice(&(rate.wrapping_mul(block_align as u32)).to_le_bytes());
    b.extend_from_slice(&block_align.to_le_bytes());
    b.extend_from_slice(&bits.to_le_bytes());
    b.extend_from_slice(b"data");
    b.extend_from_slice(&data_len.to_le_bytes());
    b.extend_from_slice(data);
    b
}

fn pcm16(channels: u16, rate: u32, frames: usize) -> Vec<u8> {
    let data: Vec<u8> = (0..frames * channels as usize)
        .flat_map(|i| ((i as i16).wrapping_mul(37)).to_le_bytes())
        .collect();
    wav(1, channels, rate, 16, data.len() as u32, &data)
}

fn decode(bytes: &[u8]) -> Result<Vec<f32>, AudioError> {
    decode_wav_bytes(bytes, "clip.wav", &AudioLimits::default()).map(|c| c.samples)
}

fn message(r: Result<Vec<f32>, AudioError>) -> String {
    let err = r.expect_err("malformed input must be rejected");
    let msg = err.to_string();
    assert!(msg.contains("clip.wav"), "the error names the input: {msg}");
    msg
}

#[test]
fn well_formed_header_decodes() {
    assert_eq!(decode(&pcm16(2, 16_000, 10)).unwrap().len(), 10);
}

#[test]
fn empty_input() {
    let msg = message(decode(&[]));
    assert!(msg.contains("empty"), "{msg}");
    let no_frames = wav(1, 1, 16_000, 16, 0, &[]);
    assert!(message(decode(&no_frames)).contains("empty"));
}

#[test]
fn empty_and_missing_files() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.wav");
    std::fs::write(&empty, b"").unwrap();
    let err = read_wav_file(&empty, &AudioLimits::default()).unwrap_err();
    assert!(matches!(err, AudioError::Empty { .. }), "{err}");
    assert!(err.to_string().contains("empty.wav"), "{err}");
    let missing = dir.path().join("missing.wav");
    let err = read_wav_file(&missing, &AudioLimits::default()).unwrap_err();
    assert!(
        matches!(err, AudioError::Io { .. }) && err.to_string().contains("missing.wav"),
        "{err}"
    );
}

#[test]
fn not_a_wav() {
    let msg = message(decode(
        b"ID3\x04\x00 this is an mp3, honest, with plenty of bytes",
    ));
    assert!(
        msg.contains("not a valid WAV") && msg.contains("RIFF"),
        "{msg}"
    );
    let mut avi = pcm16(1, 16_000, 4);
    avi[8..12].copy_from_slice(b"AVI ");
    assert!(message(decode(&avi)).contains("WAVE"));
}

#[test]
fn truncated_header() {
    let full = pcm16(1, 16_000, 100);
    let msg = message(decode(&full[..30]));
    assert!(msg.contains("truncated") && msg.contains("header"), "{msg}");
}

#[test]
fn truncated_data() {
    let full = pcm16(1, 16_000, 1000);
    let msg = message(decode(&full[..full.len() - 501]));
    assert!(msg.contains("truncated"), "{msg}");
}

#[test]
fn absurd_data_length_is_refused_before_reading() {
    // 4 GB of claimed 16-bit mono data in a 100-byte file: ~37 hours.
    let bytes = wav(1, 1, 16_000, 16, 0xFFFF_FFFE, &[0; 64]);
    let msg = message(decode(&bytes));
    assert!(msg.contains("exceeds the limit"), "{msg}");
}

#[test]
fn bad_sample_rates() {
    for rate in [0u32, 1, 7_999, 192_001, 4_000_000] {
        let msg = message(decode(&pcm16(1, rate, 8)));
        assert!(
            msg.contains("sample rate") && msg.contains(&format!("{rate} Hz")),
            "{msg}"
        );
    }
    for rate in [8_000u32, 44_100, 192_000] {
        decode(&pcm16(1, rate, 8)).unwrap();
    }
}

#[test]
fn bad_channel_counts() {
    let msg = message(decode(&wav(1, 0, 16_000, 16, 4, &[0; 4])));
    assert!(msg.contains("channels"), "{msg}");
    let msg = message(decode(&pcm16(33, 16_000, 2)));
    assert!(msg.contains("33 channels"), "{msg}");
}

#[test]
fn unsupported_encodings() {
    // A-law (format tag 6) and MPEG layer 3 (0x55).
    for (tag, bits) in [(6u16, 8u16), (0x55, 16)] {
        let msg = message(decode(&wav(tag, 1, 16_000, bits, 4, &[0; 4])));
        assert!(msg.contains("unsupported") && msg.contains("PCM"), "{msg}");
    }
    // 64-bit float.
    let msg = message(decode(&wav(3, 1, 16_000, 64, 16, &[0; 16])));
    assert!(msg.contains("bits"), "{msg}");
    // 12 bits per sample is not a whole number of bytes.
    let msg = message(decode(&wav(1, 1, 16_000, 12, 4, &[0; 4])));
    assert!(msg.contains("bits"), "{msg}");
}

#[test]
fn non_finite_float_samples() {
    let data: Vec<u8> = [0.5f32, f32::NAN, 0.1]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let msg = message(decode(&wav(3, 1, 16_000, 32, 12, &data)));
    assert!(msg.contains("sample 1") && msg.contains("finite"), "{msg}");
}

#[test]
fn too_long() {
    let limits = AudioLimits {
        max_duration_s: 1.0,
        ..AudioLimits::default()
    };
    let err = decode_wav_bytes(&pcm16(1, 8_000, 8_001), "clip.wav", &limits).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(err, AudioError::TooLong { .. }) && msg.contains("1.0 s"),
        "{msg}"
    );
    decode_wav_bytes(&pcm16(1, 8_000, 8_000), "clip.wav", &limits).unwrap();
    // The default limit is 120 s.
    let two_minutes_and_a_bit = wav(1, 1, 8_000, 16, 2 * 8_000 * 121, &[]);
    assert!(message(decode(&two_minutes_and_a_bit)).contains("120.0 s"));
}

#[test]
fn raw_pcm_errors() {
    let limits = AudioLimits::default();
    let err = decode_pcm(&[0; 5], PcmFormat::S16Le, 16_000, 1, "stream", &limits).unwrap_err();
    assert!(
        err.to_string().contains("5 bytes") && err.to_string().contains("stream"),
        "{err}"
    );
    let err = decode_pcm(&[0; 12], PcmFormat::F32Le, 16_000, 2, "stream", &limits).unwrap_err();
    assert!(err.to_string().contains("8 byte frames"), "{err}");
    let err = decode_pcm(&[], PcmFormat::S16Le, 16_000, 1, "stream", &limits).unwrap_err();
    assert!(err.to_string().contains("empty"), "{err}");
    let err = decode_pcm(&[0; 4], PcmFormat::S16Le, 1_000, 1, "stream", &limits).unwrap_err();
    assert!(err.to_string().contains("1000 Hz"), "{err}");
    let err = decode_pcm(&[0; 4], PcmFormat::S16Le, 16_000, 0, "stream", &limits).unwrap_err();
    assert!(err.to_string().contains("0 channels"), "{err}");
    let nan: Vec<u8> = f32::INFINITY.to_le_bytes().to_vec();
    let err = decode_pcm(&nan, PcmFormat::F32Le, 16_000, 1, "stream", &limits).unwrap_err();
    assert!(err.to_string().contains("finite"), "{err}");
    let long = vec![0u8; 2 * 8_000 * 121];
    let err = decode_pcm(&long, PcmFormat::S16Le, 8_000, 1, "stream", &limits).unwrap_err();
    assert!(matches!(err, AudioError::TooLong { .. }), "{err}");
}
