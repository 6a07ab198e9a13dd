//! A command's audio as it arrives in binary messages: a WAV stream (header first, the chunks
//! concatenating to one file) or raw little-endian PCM, decoded chunk by chunk to mono f32 at the
//! input rate — the same samples `audio::wav` gives for the whole file (hound's scaling, channel
//! mean), so that a streamed command and a one-shot request hear the same audio.

use crate::audio::wav::{downmix, pcm_samples, AudioError, AudioLimits, PcmFormat};

use super::protocol::AudioFormat;

/// Bytes of a WAV header the stream buffers before giving up on finding the `data` chunk.
const MAX_HEADER_BYTES: usize = 64 * 1024;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Sample {
    /// Integer PCM of this many bytes (8-bit is unsigned, as in WAV).
    Int(usize),
    F32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Layout {
    sample: Sample,
    channels: u16,
    rate_hz: u32,
}

impl Layout {
    fn frame_bytes(&self) -> usize {
        let bytes = match self.sample {
            Sample::Int(b) => b,
            Sample::F32 => 4,
        };
        bytes * self.channels as usize
    }
}

enum State {
    /// Bytes of a WAV stream before its `data` chunk.
    Header(Vec<u8>),
    /// Samples; `data_left` counts down a WAV data chunk of known size.
    Samples {
        layout: Layout,
        data_left: Option<u64>,
    },
}

pub struct AudioStream {
    origin: String,
    limits: AudioLimits,
    state: State,
    /// Bytes of an incomplete frame, waiting for the next message.
    partial: Vec<u8>,
    frames: u64,
}

impl AudioStream {
    /// `sample_rate` and `channels` describe raw PCM (a WAV header carries its own).
    pub fn new(
        format: AudioFormat,
        sample_rate: Option<u32>,
        channels: Option<u16>,
        limits: AudioLimits,
        origin: &str,
    ) -> Result<Self, AudioError> {
        let pcm = |format: PcmFormat| -> Result<State, AudioError> {
            let rate_hz = sample_rate.ok_or_else(|| AudioError::UnsupportedFormat {
                origin: origin.into(),
                message: "raw PCM needs `sample_rate`".into(),
            })?;
            let layout = Layout {
                sample: match format {
                    PcmFormat::S16Le => Sample::Int(2),
                    PcmFormat::F32Le => Sample::F32,
                },
                channels: channels.unwrap_or(1),
                rate_hz,
            };
            check_layout(origin, &layout, &limits)?;
            Ok(State::Samples {
                layout,
                data_left: None,
            })
        };
        let state = match format {
            AudioFormat::Wav => State::Header(Vec::new()),
            AudioFormat::PcmS16le => pcm(PcmFormat::S16Le)?,
            AudioFormat::PcmF32le => pcm(PcmFormat::F32Le)?,
        };
        Ok(Self {
            origin: origin.into(),
            limits,
            state,
            partial: Vec::new(),
            frames: 0,
        })
    }

    /// The input rate, once known (a WAV stream's after its header).
    pub fn sample_rate_hz(&self) -> Option<u32> {
        match &self.state {
            State::Header(_) => None,
            State::Samples { layout, .. } => Some(layout.rate_hz),
        }
    }

    /// Decodes the next message's bytes; returns the mono samples they complete.
    pub fn push(&mut self, bytes: &[u8]) -> Result<Vec<f32>, AudioError> {
        let mut bytes = bytes;
        let header_rest;
        if let State::Header(buf) = &mut self.state {
            buf.extend_from_slice(bytes);
            match parse_header(buf, &self.origin)? {
                None if buf.len() > MAX_HEADER_BYTES => {
                    return Err(AudioError::NotWav {
                        origin: self.origin.clone(),
                        message: format!("no `data` chunk in the first {MAX_HEADER_BYTES} bytes"),
                    })
                }
                None => return Ok(Vec::new()),
                Some(header) => {
                    check_layout(&self.origin, &header.layout, &self.limits)?;
                    header_rest = buf.split_off(header.data_offset);
                    bytes = &header_rest;
                    self.state = State::Samples {
                        layout: header.layout,
                        data_left: header.data_len,
                    };
                }
            }
        }
        let State::Samples { layout, data_left } = &mut self.state else {
            return Ok(Vec::new());
        };
        let layout = *layout;
        if let Some(left) = data_left {
            // Bytes after a data chunk of known size belong to trailing chunks: not audio.
            let take = (*left).min(bytes.len() as u64) as usize;
            bytes = &bytes[..take];
            *left -= take as u64;
        }
        self.partial.extend_from_slice(bytes);
        let frame = layout.frame_bytes();
        let whole = self.partial.len() / frame * frame;
        let interleaved = decode(&self.partial[..whole], layout.sample);
        self.partial.drain(..whole);
        if let Some(index) = interleaved.iter().position(|s| !s.is_finite()) {
            return Err(AudioError::NonFinite {
                origin: self.origin.clone(),
                index: self.frames as usize * layout.channels as usize + index,
            });
        }
        self.frames += (whole / frame) as u64;
        let duration_s = self.frames as f64 / layout.rate_hz as f64;
        if duration_s > self.limits.max_duration_s {
            return Err(AudioError::TooLong {
                origin: self.origin.clone(),
                duration_s,
                max_s: self.limits.max_duration_s,
            });
        }
        Ok(downmix(&interleaved, layout.channels as usize))
    }

    /// Checks that the stream ended on a whole frame, after a complete header, with some audio.
    pub fn finish(&self) -> Result<(), AudioError> {
        let origin = self.origin.clone();
        match &self.state {
            State::Header(buf) if buf.is_empty() => Err(AudioError::Empty { origin }),
            State::Header(_) => Err(AudioError::Truncated {
                origin,
                message: "the stream ended inside the WAV header".into(),
            }),
            State::Samples { layout, .. } if !self.partial.is_empty() => {
                Err(AudioError::PartialFrame {
                    origin,
                    len: self.frames as usize * layout.frame_bytes() + self.partial.len(),
                    frame: layout.frame_bytes(),
                })
            }
            State::Samples { .. } if self.frames == 0 => Err(AudioError::Empty { origin }),
            State::Samples { .. } => Ok(()),
        }
    }
}

struct Header {
    layout: Layout,
    data_offset: usize,
    data_len: Option<u64>,
}

/// The WAV header in `buf`, `None` while it is incomplete. Validates the `fmt ` chunk as hound
/// does (the reader of `audio::wav`), for the formats both read.
fn parse_header(buf: &[u8], origin: &str) -> Result<Option<Header>, AudioError> {
    let not_wav = |message: &str| AudioError::NotWav {
        origin: origin.into(),
        message: message.into(),
    };
    if buf.len() < 12 {
        return Ok(None);
    }
    if &buf[0..4] != b"RIFF" || &buf[8..12] != b"WAVE" {
        return Err(not_wav("no RIFF/WAVE tag"));
    }
    let mut pos = 12;
    let mut layout = None;
    loop {
        let Some(chunk) = buf.get(pos..pos + 8) else {
            return Ok(None);
        };
        let len = u32::from_le_bytes([chunk[4], chunk[5], chunk[6], chunk[7]]);
        let body = pos + 8;
        match &chunk[0..4] {
            b"data" => {
                let layout = layout.ok_or_else(|| not_wav("missing fmt chunk"))?;
                // Streaming writers put 0 or 0xFFFFFFFF when the length is not known yet.
                let data_len = (len != 0 && len != u32::MAX).then_some(len as u64);
                return Ok(Some(Header {
                    layout,
                    data_offset: body,
                    data_len,
                }));
            }
            id => {
                let Some(data) = buf.get(body..body + len as usize) else {
                    return Ok(None);
                };
                if id == b"fmt " {
                    layout = Some(parse_fmt(data, origin)?);
                }
                pos = body + len as usize;
            }
        }
    }
}

fn parse_fmt(fmt: &[u8], origin: &str) -> Result<Layout, AudioError> {
    let bad = |message: &str| AudioError::NotWav {
        origin: origin.into(),
        message: message.into(),
    };
    let unsupported = |message: String| AudioError::UnsupportedFormat {
        origin: origin.into(),
        message,
    };
    if fmt.len() < 16 {
        return Err(bad("fmt chunk shorter than 16 bytes"));
    }
    let u16_at = |i: usize| u16::from_le_bytes([fmt[i], fmt[i + 1]]);
    let u32_at = |i: usize| u32::from_le_bytes([fmt[i], fmt[i + 1], fmt[i + 2], fmt[i + 3]]);
    let (tag, channels, rate_hz) = (u16_at(0), u16_at(2), u32_at(4));
    let (byte_rate, block_align, mut bits) = (u32_at(8), u16_at(12), u16_at(14));
    if channels == 0 {
        return Err(bad("zero channels"));
    }
    let container = block_align / channels;
    if bits == 0 || bits % 8 != 0 || bits as u32 > container as u32 * 8 {
        return Err(bad("inconsistent bits per sample"));
    }
    if Some(byte_rate) != (block_align as u32).checked_mul(rate_hz) {
        return Err(bad("inconsistent fmt chunk"));
    }
    let float = match tag {
        1 => false,
        3 => true,
        0xFFFE => {
            if fmt.len() < 40 || u16_at(16) != 22 {
                return Err(bad("unexpected WAVEFORMATEXTENSIBLE size"));
            }
            let valid = u16_at(18);
            if valid > 0 {
                bits = valid;
            }
            const PCM: [u8; 2] = [0x01, 0x00];
            const FLOAT: [u8; 2] = [0x03, 0x00];
            const GUID_TAIL: [u8; 14] = [
                0x00, 0x00, 0x00, 0x00, 0x10, 0x00, 0x80, 0x00, 0x00, 0xAA, 0x00, 0x38, 0x9B, 0x71,
            ];
            if fmt[26..40] != GUID_TAIL {
                return Err(unsupported(
                    "a WAVEFORMATEXTENSIBLE sub-format other than PCM or float".into(),
                ));
            }
            match [fmt[24], fmt[25]] {
                PCM => false,
                FLOAT => true,
                _ => {
                    return Err(unsupported(
                        "a WAVEFORMATEXTENSIBLE sub-format other than PCM or float".into(),
                    ))
                }
            }
        }
        other => {
            return Err(unsupported(format!(
                "WAV format tag {other:#06x} (only PCM and float)"
            )))
        }
    };
    let sample = match (float, bits, container) {
        (true, 32, 4) => Sample::F32,
        (false, 8 | 16 | 24 | 32, c) if c * 8 == bits => Sample::Int(c as usize),
        (float, bits, c) => {
            let kind = if float { "float" } else { "integer" };
            return Err(unsupported(format!(
                "{bits}-bit {kind} samples in {c}-byte containers"
            )));
        }
    };
    Ok(Layout {
        sample,
        channels,
        rate_hz,
    })
}

fn check_layout(origin: &str, layout: &Layout, limits: &AudioLimits) -> Result<(), AudioError> {
    if layout.rate_hz < limits.min_sample_rate_hz || layout.rate_hz > limits.max_sample_rate_hz {
        return Err(AudioError::SampleRate {
            origin: origin.into(),
            rate_hz: layout.rate_hz,
            min_hz: limits.min_sample_rate_hz,
            max_hz: limits.max_sample_rate_hz,
        });
    }
    if layout.channels == 0 || layout.channels > limits.max_channels {
        return Err(AudioError::Channels {
            origin: origin.into(),
            channels: layout.channels,
            max: limits.max_channels,
        });
    }
    Ok(())
}

/// Interleaved samples of whole frames, scaled as hound's `i32` samples are in `audio::wav`.
fn decode(bytes: &[u8], sample: Sample) -> Vec<f32> {
    let scaled = |s: i32, bits: u32| (s as f64 * (1.0 / (1u64 << (bits - 1)) as f64)) as f32;
    match sample {
        Sample::F32 => pcm_samples(bytes, PcmFormat::F32Le),
        Sample::Int(1) => bytes
            .iter()
            .map(|&b| scaled((b as i16 - 128) as i32, 8))
            .collect(),
        Sample::Int(2) => bytes
            .chunks_exact(2)
            .map(|b| scaled(i16::from_le_bytes([b[0], b[1]]) as i32, 16))
            .collect(),
        Sample::Int(3) => bytes
            .chunks_exact(3)
            .map(|b| scaled(i32::from_le_bytes([0, b[0], b[1], b[2]]) >> 8, 24))
            .collect(),
        Sample::Int(_) => bytes
            .chunks_exact(4)
            .map(|b| scaled(i32::from_le_bytes([b[0], b[1], b[2], b[3]]), 32))
            .collect(),
    }
}

#[cfg(test)]
mod tests;
