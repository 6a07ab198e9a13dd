//! Conversation files in the message format of transformers' Qwen2.5-Omni processor and
//! qwen-omni-utils: `[{"role", "content": [parts]}]` (or `"content": "text"`), parts
//! `{"type":"text","text"}`, `{"type":"image","image":PATH}`, `{"type":"audio","audio":PATH}`,
//! `{"type":"video","video":[FRAME_PATHS…],"fps":X,"audio_track":PATH?}`. Paths are relative to the file.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::conversation::{Message, Part};

/// Where a media part's data lives.
#[derive(Debug, Clone, PartialEq)]
pub enum MediaSource {
    Image(PathBuf),
    Audio(PathBuf),
    /// Frames of a clip; `audio_track` is the sound that belongs to them (audio-in-video).
    Video {
        frames: Vec<PathBuf>,
        fps: Option<f64>,
        audio_track: Option<PathBuf>,
    },
}

#[derive(Debug, thiserror::Error)]
pub enum ConversationError {
    #[error("cannot read conversation {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

#[derive(Deserialize)]
struct RawMessage {
    role: String,
    content: RawContent,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum RawContent {
    Text(String),
    Parts(Vec<serde_json::Value>),
}

/// Reads a conversation file.
pub fn load(path: &Path) -> Result<Vec<Message<MediaSource>>, ConversationError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConversationError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let base = path.parent().unwrap_or(Path::new("."));
    parse(&text, base).map_err(|message| ConversationError::Invalid {
        path: path.to_path_buf(),
        message,
    })
}

/// Parses conversation JSON; relative paths are resolved against `base`.
pub fn parse(text: &str, base: &Path) -> Result<Vec<Message<MediaSource>>, String> {
    let raw: Vec<RawMessage> =
        serde_json::from_str(text).map_err(|e| format!("not a list of messages: {e}"))?;
    raw.into_iter()
        .enumerate()
        .map(|(i, m)| {
            let parts = match m.content {
                RawContent::Text(t) => vec![Part::Text(t)],
                RawContent::Parts(parts) => parts
                    .iter()
                    .enumerate()
                    .map(|(j, p)| {
                        parse_part(p, base).map_err(|e| format!("message {i} part {j}: {e}"))
                    })
                    .collect::<Result<_, _>>()?,
            };
            Ok(Message {
                role: m.role,
                parts,
            })
        })
        .collect()
}

fn parse_part(p: &serde_json::Value, base: &Path) -> Result<Part<MediaSource>, String> {
    let kind = p
        .get("type")
        .and_then(|t| t.as_str())
        .ok_or("missing \"type\"")?;
    let path_field = |key: &str| -> Result<PathBuf, String> {
        let s = p
            .get(key)
            .and_then(|v| v.as_str())
            .ok_or_else(|| format!("{kind} part needs a \"{key}\" path"))?;
        Ok(resolve(base, s))
    };
    match kind {
        "text" => Ok(Part::Text(
            p.get("text")
                .and_then(|t| t.as_str())
                .ok_or("text part needs \"text\"")?
                .to_string(),
        )),
        "image" => Ok(Part::Image(MediaSource::Image(path_field("image")?))),
        "audio" => Ok(Part::Audio(MediaSource::Audio(path_field("audio")?))),
        "video" => {
            let frames = p
                .get("video")
                .and_then(|v| v.as_array())
                .ok_or("video part needs \"video\": a list of frame paths")?
                .iter()
                .map(|f| {
                    f.as_str()
                        .map(|s| resolve(base, s))
                        .ok_or("frame paths must be strings")
                })
                .collect::<Result<Vec<_>, _>>()?;
            if frames.is_empty() {
                return Err("video part has no frames".into());
            }
            if p.get("audio").is_some() {
                return Err("a video's sound track is \"audio_track\" (the chat template would render \"audio\" as an audio placeholder)".into());
            }
            let fps = match p.get("fps") {
                None => None,
                Some(v) => Some(
                    v.as_f64()
                        .filter(|f| *f > 0.0)
                        .ok_or("fps must be a positive number")?,
                ),
            };
            let audio_track = match p.get("audio_track") {
                None => None,
                Some(_) => Some(path_field("audio_track")?),
            };
            Ok(Part::Video(MediaSource::Video {
                frames,
                fps,
                audio_track,
            }))
        }
        other => Err(format!("unknown part type {other:?}")),
    }
}

fn resolve(base: &Path, s: &str) -> PathBuf {
    let p = Path::new(s);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_all_part_kinds() {
        let json = r#"[{"role":"system","content":"S"},
            {"role":"user","content":[{"type":"image","image":"a.png"},{"type":"audio","audio":"/abs/b.wav"},
            {"type":"video","video":["f0.png","f1.png"],"fps":2,"audio_track":"t.wav"},{"type":"text","text":"go"}]}]"#;
        let msgs = parse(json, Path::new("/base")).unwrap();
        assert_eq!(msgs[0].parts, vec![Part::Text("S".into())]);
        assert_eq!(
            msgs[1].parts[0],
            Part::Image(MediaSource::Image("/base/a.png".into()))
        );
        assert_eq!(
            msgs[1].parts[1],
            Part::Audio(MediaSource::Audio("/abs/b.wav".into()))
        );
        assert_eq!(
            msgs[1].parts[2],
            Part::Video(MediaSource::Video {
                frames: vec!["/base/f0.png".into(), "/base/f1.png".into()],
                fps: Some(2.0),
                audio_track: Some("/base/t.wav".into()),
            })
        );
    }

    #[test]
    fn rejects_bad_parts_with_location() {
        let err = parse(
            r#"[{"role":"user","content":[{"type":"text","text":"a"},{"type":"gif"}]}]"#,
            Path::new("."),
        )
        .unwrap_err();
        assert!(
            err.contains("message 0 part 1") && err.contains("gif"),
            "{err}"
        );
        let err = parse(
            r#"[{"role":"user","content":[{"type":"video","video":["a"],"audio":"x"}]}]"#,
            Path::new("."),
        )
        .unwrap_err();
        assert!(err.contains("audio_track"), "{err}");
    }
}
