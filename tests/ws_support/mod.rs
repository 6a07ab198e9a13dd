//! Shared by the `ws_*` tests: a WebSocket client for `/v1/stream` whose every message (both ways)
//! is validated against `proto/ws/*.schema.json`, the fixture media, and one-shot `/v1/plan` calls.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Duration;

use futures::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::Message;

pub fn fixture(rel: &str) -> Vec<u8> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel);
    std::fs::read(&path).unwrap_or_else(|e| panic!("fixture {}: {e}", path.display()))
}

/// The camera frame and spoken commands of the tests (tiny model inputs).
pub const IMAGE: &str = "cases/mm_image_audio_text/image.png";
/// Another size (30 image tokens against 28).
pub const OTHER_IMAGE: &str = "cases/vision_img_168x140/image.png";
/// 5.3 s of speech: two full 2 s chunks and a tail.
pub const SPEECH: &str = "cases/audio_mid/audio.wav";
/// The same speech at 44.1 kHz, 24-bit stereo.
pub const SPEECH_44K: &str = "cases/audio_mid_44k_stereo/audio.wav";
/// 1.3 s: shorter than one chunk.
pub const SHORT: &str = "cases/mm_image_audio_text/audio.wav";
/// 60 s: the log-mel maximum rises late, so early chunks go stale.
pub const LONG: &str = "cases/audio_long/audio.wav";

/// `proto/ws/*.schema.json`, compiled; `$ref`s between the files resolve to the files.
pub struct WsSpec {
    validators: HashMap<String, jsonschema::Validator>,
}

struct Files(PathBuf);

impl jsonschema::Retrieve for Files {
    fn retrieve(
        &self,
        uri: &jsonschema::Uri<String>,
    ) -> Result<Value, Box<dyn std::error::Error + Send + Sync>> {
        let name = uri.as_str().rsplit('/').next().unwrap_or_default();
        let text = std::fs::read_to_string(self.0.join(name))?;
        Ok(serde_json::from_str(&text)?)
    }
}

impl WsSpec {
    pub fn dir() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("proto/ws")
    }

    pub fn load() -> WsSpec {
        let mut validators = HashMap::new();
        for entry in std::fs::read_dir(Self::dir()).expect("proto/ws exists") {
            let path = entry.expect("a directory entry").path();
            let name = path
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or_default()
                .to_string();
            let Some(kind) = name.strip_suffix(".schema.json") else {
                continue;
            };
            let text = std::fs::read_to_string(&path).expect("readable schema");
            let schema: Value =
                serde_json::from_str(&text).unwrap_or_else(|e| panic!("{name}: {e}"));
            let validator = jsonschema::options()
                .with_draft(jsonschema::Draft::Draft202012)
                .with_retriever(Files(Self::dir()))
                .build(&schema)
                .unwrap_or_else(|e| panic!("{name} does not compile: {e}"));
            validators.insert(kind.to_string(), validator);
        }
        WsSpec { validators }
    }

    pub fn errors(&self, schema: &str, instance: &Value) -> Vec<String> {
        let v = self
            .validators
            .get(schema)
            .unwrap_or_else(|| panic!("proto/ws has no {schema}.schema.json"));
        v.iter_errors(instance)
            .map(|e| format!("{e} at {}", e.instance_path()))
            .collect()
    }

    /// Validates a message against its type's schema and the union of its direction.
    pub fn validate(&self, union: &str, message: &Value) {
        let kind = message["type"]
            .as_str()
            .unwrap_or_else(|| panic!("no type: {message}"));
        for schema in [kind, union] {
            let errors = self.errors(schema, message);
            assert!(
                errors.is_empty(),
                "{message} does not match {schema}: {errors:?}"
            );
        }
    }
}

type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// How a session ended, as the client saw it.
#[derive(Debug, Clone, PartialEq)]
pub enum Ended {
    Closed(Option<u16>),
    /// The connection dropped without a close frame.
    Dropped,
}

pub struct Client {
    socket: Socket,
    pub spec: std::sync::Arc<WsSpec>,
    /// Every event received, in order.
    pub events: Vec<Value>,
}

pub const EVENT_TIMEOUT: Duration = Duration::from_secs(120);

impl Client {
    pub async fn connect(base: &str, spec: std::sync::Arc<WsSpec>) -> Client {
        let url = format!("{}/v1/stream", base.replacen("http://", "ws://", 1));
        let (socket, response) = tokio_tungstenite::connect_async(&url)
            .await
            .expect("WebSocket handshake");
        assert_eq!(response.status().as_u16(), 101);
        Client {
            socket,
            spec,
            events: Vec::new(),
        }
    }

    /// Connects and reads the `session` event.
    pub async fn open(base: &str, spec: std::sync::Arc<WsSpec>) -> (Client, Value) {
        let mut c = Client::connect(base, spec).await;
        let hello = c.next().await.expect("a session event");
        assert_eq!(hello["type"], "session", "{hello}");
        (c, hello)
    }

    pub async fn send(&mut self, message: Value) {
        self.spec.validate("client_message", &message);
        self.send_text(message.to_string()).await;
    }

    /// Sends text as is (also invalid messages).
    pub async fn send_text(&mut self, text: String) {
        self.socket
            .send(Message::Text(text.into()))
            .await
            .expect("send text");
    }

    pub async fn send_binary(&mut self, bytes: Vec<u8>) {
        self.socket
            .send(Message::Binary(bytes.into()))
            .await
            .expect("send binary");
    }

    /// Sends a binary message; the transport's error when the server has gone.
    pub async fn try_send_binary(&mut self, bytes: Vec<u8>) -> Result<(), String> {
        self.socket
            .send(Message::Binary(bytes.into()))
            .await
            .map_err(|e| e.to_string())
    }

    pub async fn frame(&mut self, image: Vec<u8>, timestamp: f64) {
        self.send(json!({"type": "frame", "timestamp": timestamp}))
            .await;
        self.send_binary(image).await;
    }

    /// The next event (validated), or how the session ended.
    pub async fn next_or_end(&mut self) -> Result<Value, Ended> {
        loop {
            let message = tokio::time::timeout(EVENT_TIMEOUT, self.socket.next())
                .await
                .expect("an event within the timeout");
            match message {
                Some(Ok(Message::Text(text))) => {
                    let value: Value =
                        serde_json::from_str(text.as_str()).expect("events are JSON");
                    self.spec.validate("server_event", &value);
                    self.events.push(value.clone());
                    return Ok(value);
                }
                Some(Ok(Message::Close(frame))) => {
                    return Err(Ended::Closed(frame.map(|f| u16::from(f.code))));
                }
                Some(Ok(Message::Binary(_))) => panic!("the server sends no binary messages"),
                Some(Ok(_)) => continue,
                Some(Err(_)) | None => return Err(Ended::Dropped),
            }
        }
    }

    pub async fn next(&mut self) -> Result<Value, Ended> {
        self.next_or_end().await
    }

    /// Reads events until one of `kind` (returned) — panics on a session end.
    pub async fn until(&mut self, kind: &str) -> Value {
        loop {
            let e = self
                .next()
                .await
                .unwrap_or_else(|end| panic!("session ended ({end:?}) before {kind}"));
            if e["type"] == kind {
                return e;
            }
        }
    }

    /// Reads events until the session ends; returns them and how it ended.
    pub async fn until_end(&mut self) -> (Vec<Value>, Ended) {
        let mut seen = Vec::new();
        loop {
            match self.next_or_end().await {
                Ok(e) => seen.push(e),
                Err(end) => return (seen, end),
            }
        }
    }

    /// Streams a command: `command_start`, the audio in `piece`-byte messages, `command_end`.
    pub async fn command(
        &mut self,
        id: &str,
        start: Value,
        audio: &[u8],
        piece: usize,
        pace: Duration,
    ) {
        let mut start = start;
        start["type"] = json!("command_start");
        start["id"] = json!(id);
        self.send(start).await;
        for chunk in audio.chunks(piece.max(1)) {
            self.send_binary(chunk.to_vec()).await;
            if !pace.is_zero() {
                tokio::time::sleep(pace).await;
            }
        }
        self.send(json!({"type": "command_end", "id": id})).await;
    }

    /// Events of command `id` up to its `plan` (or `error`/`cancelled`): (tokens, the final event).
    pub async fn result_of(&mut self, id: &str) -> (String, Value) {
        let mut text = String::new();
        loop {
            let e = self
                .next()
                .await
                .unwrap_or_else(|end| panic!("session ended ({end:?}) before {id}'s result"));
            if e["id"] != id {
                continue;
            }
            match e["type"].as_str() {
                Some("token") => text.push_str(e["text"].as_str().unwrap_or_default()),
                Some("plan" | "error" | "cancelled") => return (text, e),
                _ => {}
            }
        }
    }

    pub async fn close(mut self) {
        let _ = self
            .socket
            .close(Some(tokio_tungstenite::tungstenite::protocol::CloseFrame {
                code: CloseCode::Normal,
                reason: "".into(),
            }))
            .await;
    }
}

/// `POST /v1/plan` (multipart) with an image, a WAV and options; the JSON answer.
pub async fn one_shot(base: &str, image: &[u8], wav: &[u8], options: &Value) -> Value {
    use reqwest::multipart::{Form, Part};
    let form = Form::new()
        .part("image", Part::bytes(image.to_vec()).file_name("cam.png"))
        .part("audio", Part::bytes(wav.to_vec()).file_name("cmd.wav"))
        .text("options", options.to_string());
    let r = reqwest::Client::new()
        .post(format!("{base}/v1/plan"))
        .multipart(form)
        .send()
        .await
        .expect("POST /v1/plan");
    assert_eq!(r.status().as_u16(), 200);
    r.json().await.expect("a JSON plan")
}

/// The data bytes of a 16-bit mono WAV (for raw PCM commands).
pub fn pcm_of(wav: &[u8]) -> (Vec<u8>, u32) {
    let reader = hound::WavReader::new(std::io::Cursor::new(wav)).expect("a WAV");
    let spec = reader.spec();
    assert_eq!((spec.channels, spec.bits_per_sample), (1, 16));
    let samples: Vec<i16> = reader
        .into_samples::<i16>()
        .map(|s| s.expect("a sample"))
        .collect();
    (
        samples.iter().flat_map(|s| s.to_le_bytes()).collect(),
        spec.sample_rate,
    )
}

/// The parts of a streamed and a one-shot result that must agree. Only the timestamps of
/// `plan.timing` differ: the session knows its frame's, the one-shot request was given none.
pub fn same_result(streamed: &Value, one_shot: &Value) {
    assert_eq!(streamed["text"], one_shot["text"], "generated text");
    let without_timestamps = |plan: &Value| {
        let mut plan = plan.clone();
        for field in ["frame_timestamp_s", "speech_end_timestamp_s"] {
            if let Some(timing) = plan["timing"].as_object_mut() {
                timing.remove(field);
            }
        }
        plan
    };
    assert_eq!(
        without_timestamps(&streamed["plan"]),
        without_timestamps(&one_shot["plan"]),
        "parsed plan"
    );
    assert_eq!(streamed["usage"], one_shot["usage"], "usage");
    assert_eq!(streamed["finish_reason"], one_shot["finish_reason"]);
}
