//! Request media, checked before they reach the queue: base64 and `data:` URLs decoded, WAV decoded
//! (cheap, and it names truncation and over-long clips exactly), images checked by their header
//! (format, size) — full pixel decoding is the pipeline's, which reports corrupt data as a client
//! error.

use std::io::Cursor;

use base64::alphabet;
use base64::engine::{DecodePaddingMode, GeneralPurpose, GeneralPurposeConfig};
use base64::Engine as _;

use super::error::ApiError;
use super::limits::Limits;
use crate::audio::wav::{decode_wav_bytes, AudioError, AudioLimits};
use crate::pipeline::request::{AudioInput, EncodedMedia};

/// Standard alphabet; padding optional (clients differ).
const BASE64: GeneralPurpose = GeneralPurpose::new(
    &alphabet::STANDARD,
    GeneralPurposeConfig::new().with_decode_padding_mode(DecodePaddingMode::Indifferent),
);

/// What a media field holds; a `data:` URL must name a MIME type of that kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MediaKind {
    Image,
    Audio,
}

impl MediaKind {
    fn mime_prefix(self) -> &'static str {
        match self {
            MediaKind::Image => "image/",
            MediaKind::Audio => "audio/",
        }
    }

    /// Refuses a `data:` URL's MIME type of another kind (`text/html` as an image).
    pub fn check_mime(self, field: &str, mime: &str) -> Result<(), ApiError> {
        if mime.to_ascii_lowercase().starts_with(self.mime_prefix()) {
            Ok(())
        } else {
            Err(ApiError::unsupported(format!(
                "{field}: {mime:?} is not an {} type",
                self.mime_prefix().trim_end_matches('/')
            )))
        }
    }
}

/// Decodes a base64 media field; a `data:<kind>/…;base64,` prefix is accepted too.
pub fn decode_base64(field: &str, value: &str, kind: MediaKind) -> Result<Vec<u8>, ApiError> {
    let payload = match value.strip_prefix("data:") {
        Some(_) => {
            let (mime, payload) = parse_data_url(field, value)?;
            kind.check_mime(field, mime)?;
            payload
        }
        None => value,
    };
    let compact: String = payload
        .chars()
        .filter(|c| !c.is_ascii_whitespace())
        .collect();
    let bytes = BASE64
        .decode(compact.as_bytes())
        .map_err(|e| ApiError::invalid(format!("{field}: invalid base64: {e}")))?;
    if bytes.is_empty() {
        return Err(ApiError::invalid(format!("{field}: empty")));
    }
    Ok(bytes)
}

/// Splits `data:<mime>;base64,<payload>` into the MIME type and the payload.
pub fn parse_data_url<'a>(field: &str, url: &'a str) -> Result<(&'a str, &'a str), ApiError> {
    let rest = url.strip_prefix("data:").ok_or_else(|| {
        ApiError::unprocessable(format!(
            "{field}: only data: URLs are accepted (the server fetches nothing)"
        ))
    })?;
    let (meta, payload) = rest.split_once(',').ok_or_else(|| {
        ApiError::invalid(format!("{field}: a data: URL needs a ',' before its data"))
    })?;
    let mime = meta.strip_suffix(";base64").ok_or_else(|| {
        ApiError::invalid(format!(
            "{field}: the data: URL must be base64-encoded (;base64,)"
        ))
    })?;
    Ok((mime, payload))
}

/// Checks an image's format and size from its header. One rule, one status: an image is accepted
/// when neither side exceeds `max_image_side` and width × height does not exceed
/// `max_image_pixels`; otherwise 413 naming the limit.
pub fn check_image(
    origin: &str,
    bytes: Vec<u8>,
    limits: &Limits,
) -> Result<EncodedMedia, ApiError> {
    let mut reader = image::ImageReader::new(Cursor::new(&bytes))
        .with_guessed_format()
        .map_err(|e| ApiError::unprocessable(format!("{origin}: cannot read the image: {e}")))?;
    // Only the header is read here (no pixel buffer): the size rule below decides, not the
    // decoders' allocation limits.
    reader.no_limits();
    let Some(format) = reader.format() else {
        return Err(ApiError::unsupported(format!(
            "{origin}: not an image in a supported format (JPEG, PNG, WebP or BMP)"
        )));
    };
    let (w, h) = reader.into_dimensions().map_err(|e| match e {
        image::ImageError::Unsupported(u) => {
            ApiError::unsupported(format!("{origin}: unsupported image ({format:?}): {u}"))
        }
        // Some decoders refuse a header whose buffer size overflows before telling its size.
        image::ImageError::Limits(_) => ApiError::too_large(format!(
            "{origin}: the {format:?} image is too large to decode (max_image_side {}, max_image_pixels {})",
            limits.max_image_side, limits.max_image_pixels
        )),
        other => ApiError::unprocessable(format!("{origin}: corrupt {format:?} image: {other}")),
    })?;
    let pixels = w as u64 * h as u64;
    if pixels == 0 {
        return Err(ApiError::unprocessable(format!(
            "{origin}: the image is {w}×{h}"
        )));
    }
    if w.max(h) > limits.max_image_side {
        return Err(ApiError::too_large(format!(
            "{origin}: {w}×{h} has a side over the limit of {} pixels (max_image_side)",
            limits.max_image_side
        )));
    }
    if pixels > limits.max_image_pixels {
        return Err(ApiError::too_large(format!(
            "{origin}: {w}×{h} = {pixels} pixels exceeds the limit of {} (max_image_pixels)",
            limits.max_image_pixels
        )));
    }
    Ok(EncodedMedia {
        bytes,
        origin: origin.to_string(),
    })
}

/// All audio of one request (`total_s`, every clip together) against `max_audio_s`.
pub fn check_total_audio(limits: &Limits, total_s: f64) -> Result<(), ApiError> {
    if total_s > limits.max_audio_s {
        return Err(ApiError::too_large(format!(
            "{total_s:.1} s of audio in one request exceeds the limit of {:.1} s (max_audio_s)",
            limits.max_audio_s
        )));
    }
    Ok(())
}

/// Duration of a decoded clip (0 for media that are not decoded yet).
pub fn audio_duration_s(audio: &AudioInput) -> f64 {
    match audio {
        AudioInput::Samples(clip) => clip.duration_s(),
        _ => 0.0,
    }
}

/// Decodes a WAV clip; the clip travels decoded so the worker does not redo it.
pub fn decode_audio(origin: &str, bytes: &[u8], limits: &Limits) -> Result<AudioInput, ApiError> {
    if !(bytes.starts_with(b"RIFF") || bytes.starts_with(b"RF64")) {
        return Err(ApiError::unsupported(format!(
            "{origin}: not a WAV file (only WAV audio is accepted)"
        )));
    }
    let audio_limits = AudioLimits {
        max_duration_s: limits.max_audio_s,
        ..AudioLimits::default()
    };
    decode_wav_bytes(bytes, origin, &audio_limits)
        .map(AudioInput::Samples)
        .map_err(audio_error)
}

fn audio_error(e: AudioError) -> ApiError {
    let message = e.to_string();
    match e {
        AudioError::TooLong { .. } => ApiError::too_large(format!("{message} (max_audio_s)")),
        // Compressed or exotic WAV encodings; a RIFF file that fails to parse is corrupt instead.
        AudioError::UnsupportedFormat { .. } => ApiError::unsupported(message),
        _ => ApiError::unprocessable(message),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::server::error::ErrorKind;

    #[test]
    fn base64_with_and_without_padding_and_data_url() {
        assert_eq!(
            decode_base64("f", "aGk=", MediaKind::Audio).ok(),
            Some(b"hi".to_vec())
        );
        assert_eq!(
            decode_base64("f", "aGk", MediaKind::Audio).ok(),
            Some(b"hi".to_vec())
        );
        assert_eq!(
            decode_base64("f", "data:audio/wav;base64,aGk=", MediaKind::Audio).ok(),
            Some(b"hi".to_vec())
        );
        let bad = decode_base64("audio", "@@@", MediaKind::Audio)
            .err()
            .map(|e| (e.kind, e.message));
        assert!(
            matches!(bad, Some((ErrorKind::InvalidRequest, m)) if m.starts_with("audio: invalid base64"))
        );
        assert_eq!(
            decode_base64("f", "", MediaKind::Audio)
                .err()
                .map(|e| e.kind),
            Some(ErrorKind::InvalidRequest)
        );
    }

    #[test]
    fn data_urls_must_name_the_fields_kind() {
        for (kind, url) in [
            (MediaKind::Image, "data:text/html;base64,PGgxPmhpPC9oMT4="),
            (MediaKind::Image, "data:audio/wav;base64,aGk="),
            (MediaKind::Audio, "data:image/png;base64,aGk="),
        ] {
            assert_eq!(
                decode_base64("image", url, kind).err().map(|e| e.kind),
                Some(ErrorKind::UnsupportedMediaType),
                "{url} as {kind:?}"
            );
        }
        assert!(decode_base64("image", "data:image/PNG;base64,aGk=", MediaKind::Image).is_ok());
    }

    #[test]
    fn data_urls_must_be_base64_and_local() {
        assert_eq!(
            parse_data_url("u", "data:image/png;base64,AAAA").ok(),
            Some(("image/png", "AAAA"))
        );
        assert_eq!(
            parse_data_url("u", "https://example.com/a.png")
                .err()
                .map(|e| e.kind),
            Some(ErrorKind::Unprocessable)
        );
        assert_eq!(
            parse_data_url("u", "data:image/png,AAAA")
                .err()
                .map(|e| e.kind),
            Some(ErrorKind::InvalidRequest)
        );
    }

    #[test]
    fn image_headers_are_checked() {
        let mut png = Vec::new();
        let img = image::RgbImage::new(40, 30);
        img.write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png)
            .expect("encoding a PNG in memory cannot fail");
        let limits = Limits::default();
        assert!(check_image("image", png.clone(), &limits).is_ok());
        let small = Limits {
            max_image_pixels: 1000,
            ..Limits::default()
        };
        assert_eq!(
            check_image("image", png.clone(), &small)
                .err()
                .map(|e| e.kind),
            Some(ErrorKind::PayloadTooLarge)
        );
        assert_eq!(
            check_image("image", b"plain text".to_vec(), &limits)
                .err()
                .map(|e| e.kind),
            Some(ErrorKind::UnsupportedMediaType)
        );
        // A JPEG start-of-image marker followed by garbage: recognised, unreadable.
        let mut jpeg = vec![0xFF, 0xD8, 0xFF, 0xE0];
        jpeg.extend_from_slice(&[0x13; 64]);
        assert_eq!(
            check_image("image", jpeg, &limits).err().map(|e| e.kind),
            Some(ErrorKind::Unprocessable)
        );
    }

    #[test]
    fn wav_errors_are_typed() {
        let limits = Limits::default();
        assert_eq!(
            decode_audio("audio", b"RIFF\x10\x00\x00\x00WAVE", &limits)
                .err()
                .map(|e| e.kind),
            Some(ErrorKind::Unprocessable)
        );
        assert_eq!(
            decode_audio("audio", b"ID3 not a wav at all", &limits)
                .err()
                .map(|e| e.kind),
            Some(ErrorKind::UnsupportedMediaType)
        );
    }
}
