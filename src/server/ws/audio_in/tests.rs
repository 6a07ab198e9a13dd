use std::io::Cursor;

use super::*;
use crate::audio::wav::{decode_pcm, decode_wav_bytes};

fn fixture(rel: &str) -> Vec<u8> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel);
    std::fs::read(path).expect("fixture file")
}

/// Everything pushed in pieces of the given sizes (cycled), then finished.
fn streamed(
    bytes: &[u8],
    format: AudioFormat,
    rate: Option<u32>,
    channels: Option<u16>,
    pieces: &[usize],
) -> Result<Vec<f32>, AudioError> {
    let mut s = AudioStream::new(format, rate, channels, AudioLimits::default(), "test")?;
    let mut out = Vec::new();
    let mut rest = bytes;
    for &n in pieces.iter().cycle() {
        if rest.is_empty() {
            break;
        }
        let (now, later) = rest.split_at(n.min(rest.len()));
        out.extend(s.push(now)?);
        rest = later;
    }
    s.finish()?;
    Ok(out)
}

fn hound_wav(spec: hound::WavSpec, frames: usize) -> Vec<u8> {
    let mut bytes = Vec::new();
    {
        let mut w = hound::WavWriter::new(Cursor::new(&mut bytes), spec).expect("writer");
        for i in 0..frames * spec.channels as usize {
            let x = ((i as f64 * 0.37).sin() * 0.8) as f32;
            match spec.sample_format {
                hound::SampleFormat::Float => w.write_sample(x).expect("write"),
                hound::SampleFormat::Int => {
                    let max = (1i64 << (spec.bits_per_sample - 1)) - 1;
                    w.write_sample((x as f64 * max as f64) as i32)
                        .expect("write")
                }
            }
        }
        w.finalize().expect("finalize");
    }
    bytes
}

#[test]
fn fixture_wavs_decode_like_the_whole_file_whatever_the_split() {
    for rel in [
        "cases/audio_mid/audio.wav",
        "cases/audio_mid_44k_stereo/audio.wav",
    ] {
        let bytes = fixture(rel);
        let want = decode_wav_bytes(&bytes, rel, &AudioLimits::default()).expect("decodes");
        for pieces in [&[7usize, 1, 300, 4096][..], &[1 << 20], &[3]] {
            let got = streamed(&bytes, AudioFormat::Wav, None, None, pieces).expect("streams");
            assert_eq!(got, want.samples, "{rel} in pieces {pieces:?}");
        }
    }
}

#[test]
fn every_wav_sample_format_matches_hound() {
    let specs = [
        (1, 8, hound::SampleFormat::Int),
        (2, 16, hound::SampleFormat::Int),
        (3, 24, hound::SampleFormat::Int),
        (2, 32, hound::SampleFormat::Int),
        (2, 32, hound::SampleFormat::Float),
    ];
    for (channels, bits, sample_format) in specs {
        let spec = hound::WavSpec {
            channels,
            sample_rate: 22_050,
            bits_per_sample: bits,
            sample_format,
        };
        let bytes = hound_wav(spec, 1000);
        let want = decode_wav_bytes(&bytes, "w", &AudioLimits::default()).expect("decodes");
        let got = streamed(&bytes, AudioFormat::Wav, None, None, &[5, 11, 64]).expect("streams");
        assert_eq!(got, want.samples, "{spec:?}");
    }
}

#[test]
fn a_streaming_header_of_unknown_length_reads_until_the_end() {
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate: 16_000,
        bits_per_sample: 16,
        sample_format: hound::SampleFormat::Int,
    };
    let bytes = hound_wav(spec, 500);
    let want = decode_wav_bytes(&bytes, "w", &AudioLimits::default()).expect("decodes");
    // The data chunk's size field: 0xFFFFFFFF (and 0) as streaming recorders write it.
    let at = bytes
        .windows(4)
        .position(|w| w == b"data")
        .expect("data chunk")
        + 4;
    for size in [u32::MAX, 0] {
        let mut stream = bytes.clone();
        stream[at..at + 4].copy_from_slice(&size.to_le_bytes());
        let got = streamed(&stream, AudioFormat::Wav, None, None, &[100]).expect("streams");
        assert_eq!(got, want.samples);
    }
    // A known size: trailing chunks after the data are not audio.
    let mut trailing = bytes.clone();
    trailing.extend_from_slice(b"LIST\x04\x00\x00\x00abcd");
    let got = streamed(&trailing, AudioFormat::Wav, None, None, &[100]).expect("streams");
    assert_eq!(got, want.samples);
}

#[test]
fn raw_pcm_matches_decode_pcm() {
    let samples: Vec<i16> = (0..2000)
        .map(|i| ((i * 37) % 65536 - 32768) as i16)
        .collect();
    let bytes: Vec<u8> = samples.iter().flat_map(|s| s.to_le_bytes()).collect();
    let limits = AudioLimits::default();
    let want = decode_pcm(&bytes, PcmFormat::S16Le, 8_000, 2, "p", &limits).expect("decodes");
    let got =
        streamed(&bytes, AudioFormat::PcmS16le, Some(8_000), Some(2), &[3, 5]).expect("streams");
    assert_eq!(got, want.samples);
    let floats: Vec<u8> = (0..300)
        .flat_map(|i| ((i as f32) / 300.0).to_le_bytes())
        .collect();
    let want = decode_pcm(&floats, PcmFormat::F32Le, 16_000, 1, "p", &limits).expect("decodes");
    let got = streamed(&floats, AudioFormat::PcmF32le, Some(16_000), None, &[7]).expect("streams");
    assert_eq!(got, want.samples);
}

#[test]
fn bad_streams_are_refused_with_the_problem() {
    let limits = AudioLimits::default();
    assert!(matches!(
        AudioStream::new(AudioFormat::PcmS16le, None, None, limits, "p"),
        Err(AudioError::UnsupportedFormat { .. })
    ));
    assert!(matches!(
        AudioStream::new(AudioFormat::PcmS16le, Some(100), None, limits, "p"),
        Err(AudioError::SampleRate { .. })
    ));
    assert!(matches!(
        streamed(b"RIFX\0\0\0\0WAVEjunk", AudioFormat::Wav, None, None, &[4]),
        Err(AudioError::NotWav { .. })
    ));
    assert!(matches!(
        streamed(&[1, 2, 3], AudioFormat::PcmS16le, Some(16_000), None, &[3]),
        Err(AudioError::PartialFrame { .. })
    ));
    let header_only = &fixture("cases/audio_mid/audio.wav")[..20];
    assert!(matches!(
        streamed(header_only, AudioFormat::Wav, None, None, &[20]),
        Err(AudioError::Truncated { .. })
    ));
    let nan: Vec<u8> = [0.5f32, f32::NAN]
        .iter()
        .flat_map(|s| s.to_le_bytes())
        .collect();
    assert!(matches!(
        streamed(&nan, AudioFormat::PcmF32le, Some(16_000), None, &[8]),
        Err(AudioError::NonFinite { index: 1, .. })
    ));
    let short = AudioLimits {
        max_duration_s: 0.01,
        ..limits
    };
    let mut s =
        AudioStream::new(AudioFormat::PcmS16le, Some(16_000), None, short, "p").expect("valid");
    assert!(matches!(
        s.push(&vec![0u8; 2 * 161]),
        Err(AudioError::TooLong { .. })
    ));
}
