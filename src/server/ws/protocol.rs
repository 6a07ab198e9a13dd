//! The messages of `GET /v1/stream`, both ways (specified in `proto/ws/*.schema.json` and
//! `proto/ws.md`): JSON text messages tagged by `type`; camera frames and audio chunks travel as
//! binary messages after the text message that announces them.

use serde::{Deserialize, Serialize};

use crate::generate::{FinishReason, Usage};
use crate::pipeline::session::SessionStats;
use crate::pipeline::Timings;
use crate::plan::ego::EgoState;
use crate::plan::Plan;
use crate::server::error::{ApiError, ErrorKind};
use crate::server::validation::OptionsJson;

/// A client's text message.
// Parsed and consumed once per message: boxing `CommandStart` would only add an allocation.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ClientMessage {
    /// The next binary message is a camera frame (JPEG, PNG, WebP or BMP).
    Frame {
        /// Capture time in seconds on the client's clock.
        timestamp: f64,
        /// The car's state when the frame was taken; serves the commands that use this frame.
        #[serde(default)]
        ego: Option<EgoState>,
    },
    /// A spoken command begins; its audio follows as binary messages.
    CommandStart(CommandStart),
    CommandEnd {
        id: String,
        /// When the user stopped speaking, on the client's clock (`plan.timing`).
        #[serde(default)]
        timestamp: Option<f64>,
    },
    Cancel {
        id: String,
    },
    /// Application-level keep-alive for clients that cannot send WebSocket pings (browsers).
    Ping,
}

/// The fields of `command_start`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandStart {
    pub id: String,
    pub audio_format: AudioFormat,
    /// Required for raw PCM; for WAV the header's rate, checked against this when given.
    pub sample_rate: Option<u32>,
    /// Interleaved channels of raw PCM (1 when absent); WAV headers carry their own.
    pub channels: Option<u16>,
    pub prompt: Option<String>,
    pub system: Option<String>,
    #[serde(default)]
    pub options: OptionsJson,
    /// The car's state now; replaces the ego state of the command's frame.
    #[serde(default)]
    pub ego: Option<EgoState>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AudioFormat {
    /// A WAV stream: the header in the first bytes, then samples; the chunks concatenate to a WAV
    /// file (a data size of 0 or 0xFFFFFFFF means "until `command_end`").
    Wav,
    PcmS16le,
    PcmF32le,
}

/// What the server sends.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerEvent {
    /// First message of every session.
    Session {
        session_id: String,
        model: String,
        limits: LimitsView,
    },
    Accepted {
        id: String,
    },
    Token {
        id: String,
        text: String,
    },
    Plan(Box<PlanEvent>),
    Cancelled {
        id: String,
    },
    Error {
        #[serde(skip_serializing_if = "Option::is_none")]
        id: Option<String>,
        code: ErrorCode,
        message: String,
    },
    Pong,
}

#[derive(Debug, Clone, Serialize)]
pub struct PlanEvent {
    pub id: String,
    pub model: String,
    pub text: String,
    pub plan: Plan,
    pub finish_reason: FinishReason,
    pub usage: Usage,
    pub timings: Timings,
    /// Measured on the server from the arrival of `command_end`.
    pub latency: Latency,
    /// How the prompt reached the KV cache (incremental prefill).
    pub session: SessionStats,
}

#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Latency {
    pub command_end_to_first_token_ms: Option<f64>,
    pub command_end_to_plan_ms: f64,
}

/// The limits a client must respect, announced in the `session` event.
#[derive(Debug, Clone, Serialize)]
pub struct LimitsView {
    pub max_message_bytes: usize,
    pub max_control_bytes: usize,
    pub max_audio_s: f64,
    pub max_frames: usize,
    pub idle_timeout_s: f64,
}

/// Error codes of `error` events: the HTTP API's codes for what the model side refuses, plus the
/// protocol's own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// A text message that is not JSON, or not a valid message of its type.
    InvalidMessage,
    /// A JSON message whose `type` the protocol does not have.
    UnknownType,
    /// A binary message with neither a `frame` announcement nor a command receiving audio.
    UnexpectedBinary,
    MessageTooLarge,
    /// `command_end` or `cancel` naming no open command.
    UnknownCommand,
    AudioTooLong,
    TooManySessions,
    IdleTimeout,
    /// The client does not read its events.
    SlowClient,
    InvalidRequest,
    PayloadTooLarge,
    UnsupportedMediaType,
    Unprocessable,
    InfeasiblePlan,
    QueueFull,
    Loading,
    ModelUnavailable,
    ShuttingDown,
    DeadlineExceeded,
    InternalError,
}

impl ErrorCode {
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorCode::InvalidMessage => "invalid_message",
            ErrorCode::UnknownType => "unknown_type",
            ErrorCode::UnexpectedBinary => "unexpected_binary",
            ErrorCode::MessageTooLarge => "message_too_large",
            ErrorCode::UnknownCommand => "unknown_command",
            ErrorCode::AudioTooLong => "audio_too_long",
            ErrorCode::TooManySessions => "too_many_sessions",
            ErrorCode::IdleTimeout => "idle_timeout",
            ErrorCode::SlowClient => "slow_client",
            ErrorCode::InvalidRequest => "invalid_request",
            ErrorCode::PayloadTooLarge => "payload_too_large",
            ErrorCode::UnsupportedMediaType => "unsupported_media_type",
            ErrorCode::Unprocessable => "unprocessable",
            ErrorCode::InfeasiblePlan => "infeasible_plan",
            ErrorCode::QueueFull => "queue_full",
            ErrorCode::Loading => "loading",
            ErrorCode::ModelUnavailable => "model_unavailable",
            ErrorCode::ShuttingDown => "shutting_down",
            ErrorCode::DeadlineExceeded => "deadline_exceeded",
            ErrorCode::InternalError => "internal_error",
        }
    }
}

impl From<ErrorKind> for ErrorCode {
    fn from(kind: ErrorKind) -> Self {
        match kind {
            // No WebSocket message has a body deadline, and a missing API key refuses the upgrade
            // itself (HTTP 401): mapped for completeness.
            ErrorKind::InvalidRequest | ErrorKind::RequestTimeout | ErrorKind::Unauthorized => {
                ErrorCode::InvalidRequest
            }
            ErrorKind::PayloadTooLarge => ErrorCode::PayloadTooLarge,
            ErrorKind::UnsupportedMediaType => ErrorCode::UnsupportedMediaType,
            ErrorKind::Unprocessable => ErrorCode::Unprocessable,
            ErrorKind::InfeasiblePlan => ErrorCode::InfeasiblePlan,
            ErrorKind::QueueFull => ErrorCode::QueueFull,
            ErrorKind::Loading => ErrorCode::Loading,
            ErrorKind::ModelUnavailable | ErrorKind::ModelNotFound => ErrorCode::ModelUnavailable,
            ErrorKind::ShuttingDown => ErrorCode::ShuttingDown,
            ErrorKind::DeadlineExceeded => ErrorCode::DeadlineExceeded,
            ErrorKind::NotFound | ErrorKind::MethodNotAllowed => ErrorCode::InvalidMessage,
            ErrorKind::Internal => ErrorCode::InternalError,
        }
    }
}

/// A failure answered with an `error` event.
#[derive(Debug, Clone, PartialEq)]
pub struct WsError {
    pub code: ErrorCode,
    pub message: String,
}

impl WsError {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }

    pub fn event(self, id: Option<String>) -> ServerEvent {
        ServerEvent::Error {
            id,
            code: self.code,
            message: self.message,
        }
    }
}

impl From<ApiError> for WsError {
    fn from(e: ApiError) -> Self {
        Self::new(e.kind.into(), e.message)
    }
}

/// Parses a client text message: not JSON and unknown `type`s are told apart for the error code.
pub fn parse(text: &str) -> Result<ClientMessage, WsError> {
    let value: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| WsError::new(ErrorCode::InvalidMessage, format!("not JSON: {e}")))?;
    let Some(kind) = value.get("type").and_then(|t| t.as_str()) else {
        return Err(WsError::new(
            ErrorCode::InvalidMessage,
            "a message needs a string `type`",
        ));
    };
    const KNOWN: [&str; 5] = ["frame", "command_start", "command_end", "cancel", "ping"];
    if !KNOWN.contains(&kind) {
        return Err(WsError::new(
            ErrorCode::UnknownType,
            format!("unknown message type {kind:?} (expected one of {KNOWN:?})"),
        ));
    }
    let kind = kind.to_string();
    serde_json::from_value(value)
        .map_err(|e| WsError::new(ErrorCode::InvalidMessage, format!("`{kind}` message: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_client_message() {
        assert_eq!(
            parse(r#"{"type":"frame","timestamp":1.5}"#),
            Ok(ClientMessage::Frame {
                timestamp: 1.5,
                ego: None
            })
        );
        let start = parse(
            r#"{"type":"command_start","id":"c1","audio_format":"pcm_s16le","sample_rate":16000,
                "prompt":"go","options":{"max_new_tokens":8}}"#,
        );
        match start {
            Ok(ClientMessage::CommandStart(CommandStart {
                id,
                audio_format,
                sample_rate,
                options,
                ..
            })) => {
                assert_eq!(id, "c1");
                assert_eq!(audio_format, AudioFormat::PcmS16le);
                assert_eq!(sample_rate, Some(16000));
                assert_eq!(options.max_new_tokens, Some(8));
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            parse(r#"{"type":"command_end","id":"c1"}"#),
            Ok(ClientMessage::CommandEnd {
                id: "c1".into(),
                timestamp: None
            })
        );
        assert_eq!(
            parse(r#"{"type":"cancel","id":"c1"}"#),
            Ok(ClientMessage::Cancel { id: "c1".into() })
        );
        assert_eq!(parse(r#"{"type":"ping"}"#), Ok(ClientMessage::Ping));
    }

    #[test]
    fn bad_messages_get_their_codes() {
        let code = |text: &str| parse(text).err().map(|e| e.code);
        assert_eq!(code("hello"), Some(ErrorCode::InvalidMessage));
        assert_eq!(code(r#"{"id":"c1"}"#), Some(ErrorCode::InvalidMessage));
        assert_eq!(code(r#"{"type":"dance"}"#), Some(ErrorCode::UnknownType));
        assert_eq!(
            code(r#"{"type":"command_start","id":"c1","audio_format":"mp3"}"#),
            Some(ErrorCode::InvalidMessage)
        );
        assert_eq!(
            code(r#"{"type":"cancel","id":"c1","extra":1}"#),
            Some(ErrorCode::InvalidMessage)
        );
        assert_eq!(
            code(r#"{"type":"command_start","id":"c1","audio_format":"wav","extra":1}"#),
            Some(ErrorCode::InvalidMessage)
        );
        assert_eq!(code(r#"{"type":"frame"}"#), Some(ErrorCode::InvalidMessage));
    }

    #[test]
    fn events_serialise_with_their_type() {
        let e = serde_json::to_value(ServerEvent::Token {
            id: "c1".into(),
            text: "Go".into(),
        })
        .expect("serialises");
        assert_eq!(
            e,
            serde_json::json!({"type": "token", "id": "c1", "text": "Go"})
        );
        let e = serde_json::to_value(
            WsError::new(ErrorCode::UnexpectedBinary, "no command").event(None),
        )
        .expect("serialises");
        assert_eq!(
            e,
            serde_json::json!({"type": "error", "code": "unexpected_binary", "message": "no command"})
        );
        assert_eq!(ErrorCode::AudioTooLong.as_str(), "audio_too_long");
    }
}
