//! Bad input gets a typed 4xx (validated against proto/), never a 500, and the server keeps serving;
//! a full queue answers 429 with Retry-After; a panic inside a request is contained; loading is 503.

mod server_support;

use std::time::Duration;

use base64::Engine as _;
use echovla::server::{Limits, ServerConfig};
use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};
use server_support::{checked_json, jpeg_bytes, metric, wav_bytes, Scripted, Spec, TestServer};

const B64: base64::engine::GeneralPurpose = base64::engine::general_purpose::STANDARD;

fn small_limits() -> ServerConfig {
    ServerConfig {
        limits: Limits {
            max_body_bytes: 256 * 1024,
            max_audio_s: 2.0,
            max_image_pixels: 100 * 100,
            max_frames: 2,
            max_new_tokens: 64,
            ..Limits::default()
        },
        ..ServerConfig::default()
    }
}

enum Body {
    Multipart(Form),
    Json(Value),
    Raw(&'static str, Vec<u8>),
}

struct Case {
    name: &'static str,
    path: &'static str,
    body: Body,
    status: u16,
    code: &'static str,
}

fn case(
    name: &'static str,
    path: &'static str,
    body: Body,
    status: u16,
    code: &'static str,
) -> Case {
    Case {
        name,
        path,
        body,
        status,
        code,
    }
}

/// A plan request that is whole but for `part`: a text command, and a camera next to audio, so that
/// each case is refused for its part and not for what is missing.
fn form_with(part: &'static str, bytes: Vec<u8>) -> Form {
    let form = Form::new()
        .part(part, Part::bytes(bytes).file_name("x"))
        .text("prompt", "go")
        .text("options", r#"{"max_new_tokens": 4}"#);
    if part == "audio" {
        form.part(
            "image",
            Part::bytes(jpeg_bytes(32, 32)).file_name("cam.jpg"),
        )
    } else {
        form
    }
}

fn chat_with(content: Value) -> Value {
    json!({"messages": [{"role": "user", "content": content}], "max_tokens": 4})
}

fn battery() -> Vec<Case> {
    let wav = wav_bytes(1.0, 16_000);
    let truncated_wav = wav[..1000].to_vec();
    let mut corrupt_jpeg = vec![0xFF, 0xD8, 0xFF, 0xE0, 0x00, 0x10];
    corrupt_jpeg.extend_from_slice(&[0xA5; 200]);
    let jpeg = jpeg_bytes(64, 48);
    let half_jpeg = jpeg[..jpeg.len() / 2].to_vec();
    let big_jpeg = jpeg_bytes(120, 100);
    let mut mp3 = b"ID3\x04\x00\x00\x00\x00\x00\x00".to_vec();
    mp3.extend_from_slice(&[0u8; 100]);
    use Body::*;
    vec![
        case(
            "truncated WAV",
            "/v1/plan",
            Multipart(form_with("audio", truncated_wav.clone())),
            422,
            "unprocessable",
        ),
        case(
            "truncated WAV in chat",
            "/v1/chat/completions",
            Json(chat_with(
                json!([{"type": "input_audio", "input_audio": {"data": B64.encode(&truncated_wav), "format": "wav"}}]),
            )),
            422,
            "unprocessable",
        ),
        case(
            "corrupt JPEG",
            "/v1/plan",
            Multipart(form_with("image", corrupt_jpeg)),
            422,
            "unprocessable",
        ),
        // The header is intact, the scan data is cut: found when the pipeline decodes the pixels.
        case(
            "half a JPEG",
            "/v1/plan",
            Multipart(form_with("image", half_jpeg)),
            422,
            "unprocessable",
        ),
        case(
            "MP3 instead of WAV",
            "/v1/plan",
            Multipart(form_with("audio", mp3)),
            415,
            "unsupported_media_type",
        ),
        case(
            "text is not an image",
            "/v1/plan",
            Multipart(form_with("image", b"hello".to_vec())),
            415,
            "unsupported_media_type",
        ),
        case(
            "plain-text body",
            "/v1/plan",
            Raw("text/plain", b"turn left".to_vec()),
            415,
            "unsupported_media_type",
        ),
        case(
            "no content type",
            "/v1/plan",
            Raw("", b"{}".to_vec()),
            415,
            "unsupported_media_type",
        ),
        case(
            "multipart chat",
            "/v1/chat/completions",
            Multipart(Form::new().text("prompt", "x")),
            415,
            "unsupported_media_type",
        ),
        case(
            "oversized body",
            "/v1/plan",
            Json(json!({"prompt": "x", "audio": B64.encode(vec![0u8; 300 * 1024])})),
            413,
            "payload_too_large",
        ),
        case(
            "oversized multipart body",
            "/v1/plan",
            Multipart(form_with("image", vec![0xFF; 300 * 1024])),
            413,
            "payload_too_large",
        ),
        case(
            "audio too long",
            "/v1/plan",
            Multipart(form_with("audio", wav_bytes(3.0, 16_000))),
            413,
            "payload_too_large",
        ),
        case(
            "image too large",
            "/v1/plan",
            Multipart(form_with("image", big_jpeg)),
            413,
            "payload_too_large",
        ),
        case(
            "too many frames",
            "/v1/plan",
            Multipart(
                Form::new()
                    .text("prompt", "go")
                    .part("frame", Part::bytes(jpeg.clone()))
                    .part("frame", Part::bytes(jpeg.clone()))
                    .part("frame", Part::bytes(jpeg.clone())),
            ),
            413,
            "payload_too_large",
        ),
        case(
            "bad base64",
            "/v1/plan",
            Json(json!({"audio": "not*base64!"})),
            400,
            "invalid_request",
        ),
        case(
            "bad base64 in chat",
            "/v1/chat/completions",
            Json(chat_with(
                json!([{"type": "image_url", "image_url": {"url": "data:image/png;base64,@@@@"}}]),
            )),
            400,
            "invalid_request",
        ),
        case(
            "unknown field",
            "/v1/plan",
            Json(json!({"prompt": "x", "promt": "y"})),
            400,
            "invalid_request",
        ),
        case(
            "unknown option",
            "/v1/plan",
            Json(json!({"prompt": "x", "options": {"temprature": 1}})),
            400,
            "invalid_request",
        ),
        case(
            "unknown part",
            "/v1/plan",
            Multipart(Form::new().text("prompt", "x").text("sound", "y")),
            400,
            "invalid_request",
        ),
        case(
            "unknown chat field",
            "/v1/chat/completions",
            Json(json!({"messages": [], "foo": 1})),
            400,
            "invalid_request",
        ),
        case(
            "unknown content part",
            "/v1/chat/completions",
            Json(chat_with(
                json!([{"type": "video_url", "video_url": {"url": "x"}}]),
            )),
            400,
            "invalid_request",
        ),
        case(
            "non-UTF-8 prompt part",
            "/v1/plan",
            Multipart(Form::new().part("prompt", Part::bytes(vec![b'g', b'o', 0xFF, 0xFE]))),
            400,
            "invalid_request",
        ),
        case(
            "non-UTF-8 JSON",
            "/v1/plan",
            Raw("application/json", b"{\"prompt\": \"go\xFF\xFE\"}".to_vec()),
            400,
            "invalid_request",
        ),
        case(
            "malformed JSON",
            "/v1/chat/completions",
            Raw("application/json", b"{\"messages\": [".to_vec()),
            400,
            "invalid_request",
        ),
        case(
            "options not JSON",
            "/v1/plan",
            Multipart(Form::new().text("options", "{max_new_tokens: 3}")),
            400,
            "invalid_request",
        ),
        case(
            "max_new_tokens over the cap",
            "/v1/plan",
            Json(json!({"prompt": "x", "options": {"max_new_tokens": 65}})),
            422,
            "unprocessable",
        ),
        case(
            "negative temperature",
            "/v1/chat/completions",
            Json(json!({"messages": [{"role": "user", "content": "x"}], "temperature": -1})),
            422,
            "unprocessable",
        ),
        case(
            "remote image URL",
            "/v1/chat/completions",
            Json(chat_with(
                json!([{"type": "image_url", "image_url": {"url": "https://example.com/a.jpg"}}]),
            )),
            422,
            "unprocessable",
        ),
        case(
            "n = 2",
            "/v1/chat/completions",
            Json(json!({"messages": [{"role": "user", "content": "x"}], "n": 2})),
            422,
            "unprocessable",
        ),
        case(
            "empty messages",
            "/v1/chat/completions",
            Json(json!({"messages": []})),
            400,
            "invalid_request",
        ),
        case(
            "tool role",
            "/v1/chat/completions",
            Json(json!({"messages": [{"role": "tool", "content": "x"}]})),
            422,
            "unprocessable",
        ),
        case(
            "unknown model",
            "/v1/chat/completions",
            Json(json!({"model": "gpt-4o", "messages": [{"role": "user", "content": "x"}]})),
            404,
            "model_not_found",
        ),
    ]
}

async fn send(client: &reqwest::Client, base: &str, case: Case) -> reqwest::Response {
    let url = format!("{base}{}", case.path);
    let req = client.post(url);
    let req = match case.body {
        Body::Multipart(form) => req.multipart(form),
        Body::Json(v) => req.json(&v),
        Body::Raw("", bytes) => req.body(bytes),
        Body::Raw(ct, bytes) => req.header("content-type", ct).body(bytes),
    };
    req.send().await.expect("the server answers")
}

#[tokio::test]
async fn the_bad_input_battery_gets_typed_client_errors() {
    let spec = Spec::load();
    let server = TestServer::tiny(small_limits()).await;
    let client = reqwest::Client::new();
    let mut failures = Vec::new();
    for c in battery() {
        let (name, path, want, code) = (c.name, c.path, c.status, c.code);
        let r = send(&client, &server.base, c).await;
        let (status, body) = checked_json(&spec, path, "post", r).await;
        if status != want || body["error"]["code"] != code {
            failures.push(format!("{name}: got {status} {body}, want {want} {code}"));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));

    // Wrong method and unknown route: JSON errors too.
    let r = client
        .get(server.url("/v1/plan"))
        .send()
        .await
        .expect("GET");
    assert_eq!(r.status(), 405);
    let body: Value = r.json().await.expect("JSON");
    spec.validate_at("/components/schemas/Error", &body);
    let r = client
        .get(server.url("/v2/plan"))
        .send()
        .await
        .expect("GET");
    assert_eq!(r.status(), 404);
    let body: Value = r.json().await.expect("JSON");
    spec.validate_at("/components/schemas/Error", &body);
    let r = client
        .post(server.url("/v1/plan?stream=maybe"))
        .json(&json!({}))
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), 400);

    // Still serving, and nothing was a server error.
    let r = client
        .post(server.url("/v1/plan"))
        .json(&json!({"prompt": "turn left", "options": {"max_new_tokens": 3}}))
        .send()
        .await
        .expect("POST");
    let (status, body) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 200, "{body}");
    let metrics = server.metrics().await;
    let server_errors: Vec<&str> = metrics
        .lines()
        .filter(|l| l.starts_with("echovla_http_requests_total") && l.contains("status=\"500\""))
        .collect();
    assert!(server_errors.is_empty(), "{server_errors:?}");
    server.stop().await;
}

#[tokio::test]
async fn a_full_queue_answers_429_with_retry_after() {
    let spec = Spec::load();
    let config = ServerConfig {
        engine: echovla::engine::EngineConfig {
            queue_capacity: 1,
            ..Default::default()
        },
        ..ServerConfig::default()
    };
    let server = TestServer::start(config, || {
        Ok(Scripted {
            tokens: 400,
            delay: Duration::from_millis(5),
        })
    })
    .await;
    server.wait_ready().await;
    let client = reqwest::Client::new();
    let body = json!({"messages": [{"role": "user", "content": "go"}], "stream": true});
    // One running (its first token proves it left the queue), one waiting, the third refused.
    let mut running = client
        .post(server.url("/v1/chat/completions"))
        .json(&body)
        .send()
        .await
        .expect("POST");
    assert_eq!(running.status(), 200);
    let mut seen = String::new();
    while !seen.contains("t0 ") {
        let chunk = running
            .chunk()
            .await
            .expect("a chunk")
            .expect("the stream goes on");
        seen.push_str(&String::from_utf8_lossy(&chunk));
    }
    let waiting = client
        .post(server.url("/v1/chat/completions"))
        .json(&body)
        .send()
        .await
        .expect("POST");
    assert_eq!(waiting.status(), 200);
    let refused = client
        .post(server.url("/v1/chat/completions"))
        .json(&body)
        .send()
        .await
        .expect("POST");
    let retry_after: u64 = refused.headers()["retry-after"]
        .to_str()
        .ok()
        .and_then(|s| s.parse().ok())
        .expect("a numeric Retry-After");
    assert!(retry_after >= 1);
    let (status, err) = checked_json(&spec, "/v1/chat/completions", "post", refused).await;
    assert_eq!(
        (status, err["error"]["code"].as_str()),
        (429, Some("queue_full"))
    );
    // Refused before validation and preprocessing: a prompt over the text limit (413 with room in
    // the queue) gets the 429, no work done for it.
    let long = json!({"messages": [{"role": "user", "content": "go ".repeat(40_000)}]});
    let refused = client
        .post(server.url("/v1/chat/completions"))
        .json(&long)
        .send()
        .await
        .expect("POST");
    let (status, err) = checked_json(&spec, "/v1/chat/completions", "post", refused).await;
    assert_eq!(
        (status, err["error"]["code"].as_str()),
        (429, Some("queue_full"))
    );
    drop((running, waiting));
    server.stop().await;
}

#[tokio::test]
async fn a_panic_in_a_request_is_contained() {
    let spec = Spec::load();
    let server = TestServer::start(ServerConfig::default(), || {
        Ok(Scripted {
            tokens: 2,
            delay: Duration::ZERO,
        })
    })
    .await;
    server.wait_ready().await;
    let client = reqwest::Client::new();
    let r = client
        .post(server.url("/v1/plan"))
        .json(&json!({"prompt": "panic"}))
        .send()
        .await
        .expect("POST");
    let (status, err) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(
        (status, err["error"]["code"].as_str()),
        (500, Some("internal_error"))
    );
    assert!(
        err["error"]["message"]
            .as_str()
            .unwrap_or("")
            .contains("scripted panic"),
        "{err}"
    );
    // In a stream, the panic arrives as an error event.
    let r = client
        .post(server.url("/v1/plan?stream=true"))
        .json(&json!({"prompt": "panic"}))
        .send()
        .await
        .expect("POST");
    let events = server_support::parse_sse(&r.text().await.expect("body"));
    spec.validate_sse("/v1/plan", "post", &events);
    assert_eq!(events.last().map(|e| e.event.as_str()), Some("error"));
    let r = client
        .post(server.url("/v1/plan"))
        .json(&json!({"prompt": "fine"}))
        .send()
        .await
        .expect("POST");
    let (status, ok) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!((status, ok["text"].as_str()), (200, Some("t0 t1 ")));
    let text = server.metrics().await;
    assert_eq!(
        metric(&text, r#"echovla_jobs_total{outcome="panicked"}"#),
        2.0
    );
    server.stop().await;
}

#[tokio::test]
async fn loading_and_failed_loads_answer_503() {
    let spec = Spec::load();
    let (release, wait) = std::sync::mpsc::channel::<bool>();
    let server = TestServer::start(ServerConfig::default(), move || {
        let ok = wait.recv().unwrap_or(false);
        if ok {
            Ok(Scripted {
                tokens: 1,
                delay: Duration::ZERO,
            })
        } else {
            Err("the weights are gone".to_string())
        }
    })
    .await;
    let client = reqwest::Client::new();
    let r = client.get(server.url("/health")).send().await.expect("GET");
    assert_eq!(checked_json(&spec, "/health", "get", r).await.0, 200);
    for (path, method) in [
        ("/ready", "get"),
        ("/v1/models", "get"),
        ("/v1/plan", "post"),
    ] {
        let req = if method == "get" {
            client.get(server.url(path))
        } else {
            client.post(server.url(path)).json(&json!({"prompt": "x"}))
        };
        let (status, err) =
            checked_json(&spec, path, method, req.send().await.expect("send")).await;
        assert_eq!(
            (status, err["error"]["code"].as_str()),
            (503, Some("loading")),
            "{path}"
        );
    }
    release.send(false).expect("the loader waits");
    assert!(server.engine.wait_stopped(Duration::from_secs(5)));
    let r = client.get(server.url("/ready")).send().await.expect("GET");
    let (status, err) = checked_json(&spec, "/ready", "get", r).await;
    assert_eq!(
        (status, err["error"]["code"].as_str()),
        (503, Some("model_unavailable"))
    );
    assert!(err["error"]["message"]
        .as_str()
        .unwrap_or("")
        .contains("the weights are gone"));
    server.stop().await;
}
