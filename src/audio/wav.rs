//! Decoding of a spoken command: WAV (PCM 8/16/24/32-bit integer, 32-bit float, any channel count) and
//! raw little-endian PCM for streaming clients, down-mixed to mono f32 in [-1, 1].
//!
//! Integer samples are scaled by 2^(bits−1), as soundfile (and so librosa, the reference's loader) does.
//! Every header is checked against [`AudioLimits`] before any sample is read, so an absurd header never
//! allocates.

use std::io::{Read, Seek};
use std::path::Path;

/// Mono samples at their original rate.
#[derive(Debug, Clone, PartialEq)]
pub struct AudioClip {
    pub samples: Vec<f32>,
    pub sample_rate_hz: u32,
}

impl AudioClip {
    pub fn duration_s(&self) -> f64 {
        self.samples.len() as f64 / self.sample_rate_hz as f64
    }
}

/// What a request may carry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AudioLimits {
    pub max_duration_s: f64,
    pub min_sample_rate_hz: u32,
    pub max_sample_rate_hz: u32,
    pub max_channels: u16,
}

impl Default for AudioLimits {
    fn default() -> Self {
        Self {
            max_duration_s: 120.0,
            min_sample_rate_hz: 8_000,
            max_sample_rate_hz: 192_000,
            max_channels: 32,
        }
    }
}

/// Raw PCM sample formats accepted from streaming clients.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PcmFormat {
    S16Le,
    F32Le,
}

impl std::str::FromStr for PcmFormat {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "s16le" => Ok(PcmFormat::S16Le),
            "f32le" => Ok(PcmFormat::F32Le),
            other => Err(format!(
                "unknown raw PCM format {other:?} (expected s16le or f32le)"
            )),
        }
    }
}

impl PcmFormat {
    pub fn bytes_per_sample(self) -> usize {
        match self {
            PcmFormat::S16Le => 2,
            PcmFormat::F32Le => 4,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum AudioError {
    #[error("cannot read audio file {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{origin}: not a valid WAV file: {message}")]
    NotWav { origin: String, message: String },
    #[error("{origin}: the audio is empty")]
    Empty { origin: String },
    #[error("{origin}: unsupported sample format: {message}")]
    UnsupportedFormat { origin: String, message: String },
    #[error("{origin}: sample rate {rate_hz} Hz outside the accepted {min_hz}..={max_hz} Hz")]
    SampleRate {
        origin: String,
        rate_hz: u32,
        min_hz: u32,
        max_hz: u32,
    },
    #[error("{origin}: {channels} channels (at most {max} accepted)")]
    Channels {
        origin: String,
        channels: u16,
        max: u16,
    },
    #[error("{origin}: {duration_s:.1} s of audio exceeds the limit of {max_s:.1} s")]
    TooLong {
        origin: String,
        duration_s: f64,
        max_s: f64,
    },
    #[error("{origin}: the file is truncated or corrupt: {message}")]
    Truncated { origin: String, message: String },
    #[error("{origin}: raw PCM of {len} bytes is not a whole number of {frame} byte frames")]
    PartialFrame {
        origin: String,
        len: usize,
        frame: usize,
    },
    #[error("{origin}: sample {index} is not a finite number")]
    NonFinite { origin: String, index: usize },
    #[error(
        "{origin}: sample {index} is {value:e}, beyond ±{MAX_FLOAT_SAMPLE} (+24 dBFS): not audio"
    )]
    OutOfRange {
        origin: String,
        index: usize,
        value: f32,
    },
}

/// Largest magnitude a float sample may have. Float WAVs may exceed full scale (±1) a little after
/// mixing; +24 dBFS is far past any real recording, and refusing beyond it keeps energy features finite.
pub const MAX_FLOAT_SAMPLE: f32 = 16.0;

/// Reads and decodes a WAV file.
pub fn read_wav_file(path: &Path, limits: &AudioLimits) -> Result<AudioClip, AudioError> {
    let origin = path.display().to_string();
    let io = |source| AudioError::Io {
        path: origin.clone(),
        source,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    if file.metadata().map_err(io)?.len() == 0 {
        return Err(AudioError::Empty { origin });
    }
    decode_wav(std::io::BufReader::new(file), &origin, limits)
}

/// Decodes a WAV held in memory; `origin` names it in errors (a file name or a request part).
pub fn decode_wav_bytes(
    bytes: &[u8],
    origin: &str,
    limits: &AudioLimits,
) -> Result<AudioClip, AudioError> {
    if bytes.is_empty() {
        return Err(AudioError::Empty {
            origin: origin.into(),
        });
    }
    decode_wav(std::io::Cursor::new(bytes), origin, limits)
}

fn decode_wav<R: Read + Seek>(
    reader: R,
    origin: &str,
    limits: &AudioLimits,
) -> Result<AudioClip, AudioError> {
    let mut wav = hound::WavReader::new(reader).map_err(|e| header_error(origin, e))?;
    let spec = wav.spec();
    check_rate_and_channels(origin, spec.sample_rate, spec.channels, limits)?;
    // The header's frame count is checked before reading; the reader still stops at the real end.
    let frames = wav.duration() as u64;
    check_duration(origin, frames, spec.sample_rate, limits)?;
    if frames == 0 {
        return Err(AudioError::Empty {
            origin: origin.into(),
        });
    }
    let channels = spec.channels as usize;
    let interleaved: Vec<f32> = match (spec.sample_format, spec.bits_per_sample) {
        (hound::SampleFormat::Float, 32) => {
            let samples = collect(origin, wav.samples::<f32>(), |s| s)?;
            check_finite(origin, &samples)?;
            samples
        }
        (hound::SampleFormat::Int, bits @ (8 | 16 | 24 | 32)) => {
            let scale = 1.0 / (1u64 << (bits - 1)) as f64;
            collect(origin, wav.samples::<i32>(), |s| (s as f64 * scale) as f32)?
        }
        (format, bits) => {
            return Err(AudioError::UnsupportedFormat {
                origin: origin.into(),
                message: format!("{bits}-bit {format:?}"),
            })
        }
    };
    if !interleaved.len().is_multiple_of(channels) {
        return Err(AudioError::Truncated {
            origin: origin.into(),
            message: "the last frame is incomplete".into(),
        });
    }
    Ok(AudioClip {
        samples: downmix(&interleaved, channels),
        sample_rate_hz: spec.sample_rate,
    })
}

/// Maps a header-parsing failure of hound to the error that names the problem.
fn header_error(origin: &str, e: hound::Error) -> AudioError {
    match e {
        // hound reports a short read as a plain I/O error ("Failed to read enough bytes").
        hound::Error::IoError(e) => AudioError::Truncated {
            origin: origin.into(),
            message: format!("the file ends inside the WAV header ({e})"),
        },
        hound::Error::Unsupported => AudioError::UnsupportedFormat {
            origin: origin.into(),
            message: "the WAV encoding is not PCM integer or 32-bit float".into(),
        },
        hound::Error::TooWide => AudioError::UnsupportedFormat {
            origin: origin.into(),
            message: "samples wider than 32 bits".into(),
        },
        other => AudioError::NotWav {
            origin: origin.into(),
            message: other.to_string(),
        },
    }
}

/// Float samples must be finite and within ±[`MAX_FLOAT_SAMPLE`].
fn check_finite(origin: &str, samples: &[f32]) -> Result<(), AudioError> {
    match samples
        .iter()
        .position(|s| !s.is_finite() || s.abs() > MAX_FLOAT_SAMPLE)
    {
        Some(index) if !samples[index].is_finite() => Err(AudioError::NonFinite {
            origin: origin.into(),
            index,
        }),
        Some(index) => Err(AudioError::OutOfRange {
            origin: origin.into(),
            index,
            value: samples[index],
        }),
        None => Ok(()),
    }
}

fn collect<T, I: Iterator<Item = hound::Result<T>>>(
    origin: &str,
    samples: I,
    convert: impl Fn(T) -> f32,
) -> Result<Vec<f32>, AudioError> {
    samples
        .map(|s| {
            s.map(&convert).map_err(|e| AudioError::Truncated {
                origin: origin.into(),
                message: e.to_string(),
            })
        })
        .collect()
}

/// Decodes raw little-endian PCM (`channels` interleaved) to mono.
pub fn decode_pcm(
    bytes: &[u8],
    format: PcmFormat,
    sample_rate_hz: u32,
    channels: u16,
    origin: &str,
    limits: &AudioLimits,
) -> Result<AudioClip, AudioError> {
    check_rate_and_channels(origin, sample_rate_hz, channels, limits)?;
    if bytes.is_empty() {
        return Err(AudioError::Empty {
            origin: origin.into(),
        });
    }
    let frame = format.bytes_per_sample() * channels as usize;
    if !bytes.len().is_multiple_of(frame) {
        return Err(AudioError::PartialFrame {
            origin: origin.into(),
            len: bytes.len(),
            frame,
        });
    }
    check_duration(origin, (bytes.len() / frame) as u64, sample_rate_hz, limits)?;
    let interleaved = pcm_samples(bytes, format);
    check_finite(origin, &interleaved)?;
    Ok(AudioClip {
        samples: downmix(&interleaved, channels as usize),
        sample_rate_hz,
    })
}

/// Little-endian PCM bytes (a whole number of samples) to f32 samples.
pub fn pcm_samples(bytes: &[u8], format: PcmFormat) -> Vec<f32> {
    match format {
        PcmFormat::S16Le => bytes
            .chunks_exact(2)
            .map(|b| i16::from_le_bytes([b[0], b[1]]) as f32 / 32768.0)
            .collect(),
        PcmFormat::F32Le => bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
    }
}

fn check_rate_and_channels(
    origin: &str,
    rate_hz: u32,
    channels: u16,
    limits: &AudioLimits,
) -> Result<(), AudioError> {
    if rate_hz < limits.min_sample_rate_hz || rate_hz > limits.max_sample_rate_hz {
        return Err(AudioError::SampleRate {
            origin: origin.into(),
            rate_hz,
            min_hz: limits.min_sample_rate_hz,
            max_hz: limits.max_sample_rate_hz,
        });
    }
    if channels == 0 || channels > limits.max_channels {
        return Err(AudioError::Channels {
            origin: origin.into(),
            channels,
            max: limits.max_channels,
        });
    }
    Ok(())
}

fn check_duration(
    origin: &str,
    frames: u64,
    rate_hz: u32,
    limits: &AudioLimits,
) -> Result<(), AudioError> {
    let duration_s = frames as f64 / rate_hz as f64;
    if duration_s > limits.max_duration_s {
        return Err(AudioError::TooLong {
            origin: origin.into(),
            duration_s,
            max_s: limits.max_duration_s,
        });
    }
    Ok(())
}

/// Channel mean, as librosa's `to_mono`.
pub(crate) fn downmix(interleaved: &[f32], channels: usize) -> Vec<f32> {
    if channels == 1 {
        return interleaved.to_vec();
    }
    interleaved
        .chunks_exact(channels)
        .map(|frame| frame.iter().sum::<f32>() / channels as f32)
        .collect()
}

/// Writes mono f32 samples as a 32-bit float WAV (used by the augment tool and tests).
pub fn write_wav_f32(path: &Path, clip: &AudioClip) -> Result<(), AudioError> {
    let origin = path.display().to_string();
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate: clip.sample_rate_hz,
        bits_per_sample: 32,
        sample_format: hound::SampleFormat::Float,
    };
    let io = |e: hound::Error| AudioError::Io {
        path: origin.clone(),
        source: match e {
            hound::Error::IoError(e) => e,
            other => std::io::Error::other(other.to_string()),
        },
    };
    let mut writer = hound::WavWriter::create(path, spec).map_err(io)?;
    for &s in &clip.samples {
        writer.write_sample(s).map_err(io)?;
    }
    writer.finalize().map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn encode(
        spec: hound::WavSpec,
        write: impl FnOnce(&mut hound::WavWriter<&mut std::io::Cursor<Vec<u8>>>),
    ) -> Vec<u8> {
        let mut cursor = std::io::Cursor::new(Vec::new());
        {
            let mut w = hound::WavWriter::new(&mut cursor, spec).unwrap();
            write(&mut w);
            w.finalize().unwrap();
        }
        cursor.into_inner()
    }

    fn int_spec(bits: u16, channels: u16) -> hound::WavSpec {
        hound::WavSpec {
            channels,
            sample_rate: 22_050,
            bits_per_sample: bits,
            sample_format: hound::SampleFormat::Int,
        }
    }

    #[test]
    fn integer_depths_scale_like_soundfile() {
        for bits in [8u16, 16, 24, 32] {
            let full = 1i64 << (bits - 1);
            let values = [-full, -full / 2, 0, full / 4, full - 1];
            let bytes = encode(int_spec(bits, 1), |w| {
                for v in values {
                    w.write_sample(v as i32).unwrap();
                }
            });
            let clip = decode_wav_bytes(&bytes, "t.wav", &AudioLimits::default()).unwrap();
            assert_eq!(clip.sample_rate_hz, 22_050);
            let want: Vec<f32> = values
                .iter()
                .map(|v| (*v as f64 / full as f64) as f32)
                .collect();
            assert_eq!(clip.samples, want, "{bits}-bit");
        }
    }

    #[test]
    fn float_and_channel_mean() {
        let spec = hound::WavSpec {
            channels: 3,
            sample_rate: 48_000,
            bits_per_sample: 32,
            sample_format: hound::SampleFormat::Float,
        };
        let bytes = encode(spec, |w| {
            for v in [0.3f32, -0.6, 0.9, 1.5, 0.0, 0.0] {
                w.write_sample(v).unwrap();
            }
        });
        let clip = decode_wav_bytes(&bytes, "t.wav", &AudioLimits::default()).unwrap();
        assert_eq!(clip.samples, vec![(0.3f32 + -0.6 + 0.9) / 3.0, 1.5 / 3.0]);
        assert!((clip.duration_s() - 2.0 / 48_000.0).abs() < 1e-12);
    }

    #[test]
    fn raw_pcm_both_formats() {
        let s16: Vec<u8> = [i16::MIN, 0, 16_384, -16_384]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let clip = decode_pcm(
            &s16,
            PcmFormat::S16Le,
            16_000,
            2,
            "pcm",
            &AudioLimits::default(),
        )
        .unwrap();
        assert_eq!(clip.samples, vec![-0.5, 0.0]);
        let f32s: Vec<u8> = [0.25f32, -1.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let clip = decode_pcm(
            &f32s,
            PcmFormat::F32Le,
            8_000,
            1,
            "pcm",
            &AudioLimits::default(),
        )
        .unwrap();
        assert_eq!(clip.samples, vec![0.25, -1.0]);
        assert_eq!("s16le".parse::<PcmFormat>(), Ok(PcmFormat::S16Le));
        assert!("s24le".parse::<PcmFormat>().unwrap_err().contains("s24le"));
    }
}
