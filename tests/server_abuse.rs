//! Hostile clients (issue 20): requests that pass every documented limit must still not take the
//! server down or starve other clients. Each test bounds what it measures (time to refuse, sockets
//! held, tokens generated) instead of pushing the machine to its limits.

mod server_support;

use std::io::Cursor;
use std::time::{Duration, Instant};

use echovla::engine::PipelineBackend;
use echovla::pipeline::Pipeline;
use echovla::server::{Limits, ServerConfig};
use serde_json::{json, Value};
use server_support::{b64, metric, wait_metric, wav_bytes, Spec, TestServer};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

const GONE: &str = r#"echovla_cancellations_total{reason="client_gone"}"#;

fn load_demo() -> Result<PipelineBackend, String> {
    let pipeline = Pipeline::demo(&candle_core::Device::Cpu).map_err(|e| e.to_string())?;
    PipelineBackend::new(pipeline).map_err(|e| e.to_string())
}

async fn demo(config: ServerConfig) -> TestServer {
    let server = TestServer::start(config, load_demo).await;
    server.wait_ready().await;
    server
}

/// Posts JSON; the status, the JSON body (validated against the spec) and how long it took.
async fn post(server: &TestServer, path: &str, body: &Value) -> (u16, Value, Duration) {
    let t = Instant::now();
    let r = reqwest::Client::new()
        .post(server.url(path))
        .json(body)
        .send()
        .await
        .expect("POST");
    let status = r.status().as_u16();
    let json: Value = r.json().await.expect("a JSON body");
    let took = t.elapsed();
    let spec = Spec::load();
    spec.validate_response(path, "post", status, "application/json", &json);
    (status, json, took)
}

fn message(body: &Value) -> &str {
    body["error"]["message"].as_str().unwrap_or_default()
}

fn png(width: u32, height: u32) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    image::RgbImage::new(width, height)
        .write_to(&mut out, image::ImageFormat::Png)
        .expect("in-memory PNG");
    out.into_inner()
}

/// A PNG whose header claims `width`×`height` (no pixel data: only the header is read).
fn png_header(width: u32, height: u32) -> Vec<u8> {
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let crc = crc32(&ihdr);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    out.extend_from_slice(&13u32.to_be_bytes());
    out.extend_from_slice(&ihdr);
    out.extend_from_slice(&crc.to_be_bytes());
    // An empty IDAT: decoders read the header up to the first data chunk.
    out.extend_from_slice(&0u32.to_be_bytes());
    out.extend_from_slice(b"IDAT");
    out.extend_from_slice(&crc32(b"IDAT").to_be_bytes());
    out
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// A 32-bit float mono WAV of `samples` at 16 kHz.
fn float_wav(samples: &[f32]) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate: 16_000,
        bits_per_sample: 32,
        sample_format: hound::SampleFormat::Float,
    };
    let mut w = hound::WavWriter::new(&mut out, spec).expect("WAV writer");
    for &s in samples {
        w.write_sample(s).expect("write a sample");
    }
    w.finalize().expect("finish the WAV");
    out.into_inner()
}

#[tokio::test]
async fn a_prompt_past_the_context_is_refused_before_any_model_work() {
    let server = demo(ServerConfig::default()).await;
    // The demo tokenizer is one token per byte: 65,536 bytes (exactly --max-text-bytes) → 66 k tokens.
    let (status, body, took) =
        post(&server, "/v1/plan", &json!({"prompt": "a".repeat(65_536)})).await;
    assert_eq!(status, 413, "{body}");
    assert!(message(&body).contains("max_context_tokens"), "{body}");
    assert!(took < Duration::from_secs(5), "refused in {took:?}");
    // 5,000 one-letter chat messages: each costs its template tokens too.
    let messages: Vec<Value> = (0..5000)
        .map(|_| json!({"role": "user", "content": "a"}))
        .collect();
    let (status, body, took) = post(
        &server,
        "/v1/chat/completions",
        &json!({"messages": messages, "max_tokens": 4}),
    )
    .await;
    assert_eq!(status, 413, "{body}");
    assert!(took < Duration::from_secs(5), "refused in {took:?}");
    assert_eq!(
        metric(&server.metrics().await, "echovla_generated_tokens_total"),
        0.0
    );
    // The budget counts max_new_tokens: a prompt that fits alone (the ~740-token default driving
    // prompt) is refused with them.
    let server_small = demo(ServerConfig {
        limits: Limits {
            max_context_tokens: Some(1200),
            ..Limits::default()
        },
        ..ServerConfig::default()
    })
    .await;
    let ok = json!({"prompt": "turn left", "options": {"max_new_tokens": 4}});
    assert_eq!(post(&server_small, "/v1/plan", &ok).await.0, 200);
    let over = json!({"prompt": "turn left", "options": {"max_new_tokens": 1000}});
    let (status, body, _) = post(&server_small, "/v1/plan", &over).await;
    assert_eq!(status, 413, "{body}");
    assert!(message(&body).contains("context of 1200 tokens"), "{body}");
    server_small.stop().await;
    // And the next valid request succeeds.
    assert_eq!(post(&server, "/v1/plan", &ok).await.0, 200);
    server.stop().await;
}

#[tokio::test]
async fn pixel_options_cannot_resize_past_the_server_limit() {
    let server = demo(ServerConfig::default()).await;
    let image = b64(&png(28, 28));
    for (min, max) in [
        (Some(16_777_216u64), Some(16_777_216u64)),
        (None, Some(u64::MAX)),
        (Some(u64::MAX), None),
    ] {
        let mut options = json!({"max_new_tokens": 2});
        if let Some(v) = min {
            options["min_pixels"] = json!(v);
        }
        if let Some(v) = max {
            options["max_pixels"] = json!(v);
        }
        let body = json!({"image": image, "prompt": "go", "options": options});
        let (status, body, took) = post(&server, "/v1/plan", &body).await;
        assert_eq!(status, 422, "{body}");
        assert!(message(&body).contains("max_resized_pixels"), "{body}");
        assert!(took < Duration::from_secs(2), "refused in {took:?}");
    }
    let fine = json!({"image": image, "prompt": "go", "options": {"max_new_tokens": 2, "min_pixels": 12544}});
    assert_eq!(post(&server, "/v1/plan", &fine).await.0, 200);
    server.stop().await;
}

#[tokio::test]
async fn overflowing_timeouts_are_refused_not_panicked() {
    let server = demo(ServerConfig::default()).await;
    for t in [
        json!(1e308),
        json!(1e20),
        json!(301.0),
        json!(-1.0),
        json!(0),
    ] {
        let body = json!({"prompt": "go", "options": {"timeout_s": t}});
        let (status, body, _) = post(&server, "/v1/plan", &body).await;
        assert_eq!(status, 422, "timeout_s {t}: {body}");
        assert!(message(&body).contains("timeout_s"), "{body}");
    }
    let ok = json!({"prompt": "go", "options": {"max_new_tokens": 2, "timeout_s": 30}});
    assert_eq!(post(&server, "/v1/plan", &ok).await.0, 200);
    server.stop().await;
}

/// Reads until the peer closes; what it sent, or `None` when it kept the socket open past `within`.
async fn read_until_closed(stream: &mut TcpStream, within: Duration) -> Option<String> {
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let until = Instant::now() + within;
    loop {
        let left = until.checked_duration_since(Instant::now())?;
        match tokio::time::timeout(left, stream.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return Some(String::from_utf8_lossy(&got).into_owned()),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
            Err(_) => return None,
        }
    }
}

fn quick_timeouts() -> ServerConfig {
    ServerConfig {
        limits: Limits {
            header_timeout: Duration::from_secs(1),
            body_timeout: Duration::from_secs(1),
            max_connections: 64,
            ..Limits::default()
        },
        ..ServerConfig::default()
    }
}

#[tokio::test]
async fn slow_and_idle_clients_are_timed_out() {
    let server = demo(quick_timeouts()).await;
    let addr = server.base.trim_start_matches("http://").to_string();
    // Headers at one byte per 0.4 s: closed once the header timeout passes.
    let mut slow = TcpStream::connect(&addr).await.expect("connect");
    let t = Instant::now();
    for b in b"POST /v1/plan HTTP/1.1\r\nHost: x\r\n".iter().take(6) {
        if slow.write_all(&[*b]).await.is_err() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(400)).await;
    }
    assert!(
        read_until_closed(&mut slow, Duration::from_secs(5))
            .await
            .is_some(),
        "a dribbled head is dropped"
    );
    assert!(t.elapsed() < Duration::from_secs(6));
    // A Content-Length larger than what is sent, and a chunked body that never ends: 408.
    for head in [
        "POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{\"prompt\":",
        "POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n5\r\n{\"pro\r\n",
    ] {
        let mut s = TcpStream::connect(&addr).await.expect("connect");
        s.write_all(head.as_bytes()).await.expect("send the head");
        let t = Instant::now();
        let reply = read_until_closed(&mut s, Duration::from_secs(5))
            .await
            .expect("the server answers and closes");
        assert!(reply.starts_with("HTTP/1.1 408"), "{reply}");
        assert!(reply.contains("request_timeout"), "{reply}");
        assert!(t.elapsed() < Duration::from_secs(4), "{:?}", t.elapsed());
    }
    // An idle keep-alive connection (after one full exchange) is closed too.
    let mut idle = TcpStream::connect(&addr).await.expect("connect");
    idle.write_all(b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .expect("send");
    let mut buf = [0u8; 1024];
    let n = idle.read(&mut buf).await.expect("a response");
    assert!(String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 200"));
    assert!(
        read_until_closed(&mut idle, Duration::from_secs(4))
            .await
            .is_some(),
        "an idle keep-alive connection is closed"
    );
    server.stop().await;
}

#[tokio::test]
async fn a_crowd_of_idle_sockets_does_not_starve_real_clients() {
    let mut config = quick_timeouts();
    config.limits.header_timeout = Duration::from_secs(2);
    config.limits.max_connections = 48;
    let server = demo(config).await;
    let addr = server.base.trim_start_matches("http://").to_string();
    // 40 sockets that never send a byte, under the cap: real clients are still served at once.
    let mut idle = Vec::new();
    for _ in 0..40 {
        idle.push(TcpStream::connect(&addr).await.expect("connect"));
    }
    let client = reqwest::Client::new();
    let t = Instant::now();
    let r = client.get(server.url("/health")).send().await.expect("GET");
    assert_eq!(r.status(), 200);
    assert!(
        t.elapsed() < Duration::from_millis(500),
        "{:?}",
        t.elapsed()
    );
    // Past the cap: refused at once with 503 and a JSON body, not queued.
    let mut over = Vec::new();
    for _ in 0..20 {
        over.push(TcpStream::connect(&addr).await.expect("connect"));
    }
    let mut last = over.pop().expect("twenty sockets");
    let reply = read_until_closed(&mut last, Duration::from_secs(2))
        .await
        .expect("answered and closed");
    assert!(reply.starts_with("HTTP/1.1 503"), "{reply}");
    assert!(reply.contains("retry-after"), "{reply}");
    // The idle ones are closed by the header timeout; then the cap has room again.
    for s in &mut idle {
        assert!(read_until_closed(s, Duration::from_secs(5)).await.is_some());
    }
    drop(over);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let r = client.get(server.url("/health")).send().await.expect("GET");
    assert_eq!(r.status(), 200);
    server.stop().await;
}

#[tokio::test]
async fn a_client_gone_from_a_plain_request_stops_its_generation() {
    let server = demo(ServerConfig {
        limits: Limits {
            max_new_tokens: 20_000,
            ..Limits::default()
        },
        ..ServerConfig::default()
    })
    .await;
    let client = reqwest::Client::builder()
        .timeout(Duration::from_millis(500))
        .build()
        .expect("client");
    for (path, body) in [
        (
            "/v1/plan",
            json!({"prompt": "keep talking", "options": {"max_new_tokens": 20000, "ignore_eos": true}}),
        ),
        (
            "/v1/chat/completions",
            json!({"messages": [{"role": "user", "content": "keep talking"}], "max_tokens": 20000, "ignore_eos": true}),
        ),
    ] {
        let before = metric(&server.metrics().await, GONE);
        let before = if before.is_nan() { 0.0 } else { before };
        let r = client.post(server.url(path)).json(&body).send().await;
        assert!(r.is_err(), "the client gave up after 0.5 s");
        assert_eq!(
            wait_metric(&server, GONE, before + 1.0).await,
            before + 1.0,
            "{path}"
        );
    }
    let generated = metric(&server.metrics().await, "echovla_generated_tokens_total");
    assert!(
        generated < 20_000.0,
        "the work stopped early: {generated} tokens"
    );
    server.stop().await;
}

#[tokio::test]
async fn a_client_gone_during_the_prefill_frees_the_worker_at_the_next_chunk() {
    let server = demo(ServerConfig::default()).await;
    let quitter = reqwest::Client::builder()
        .timeout(Duration::from_millis(300))
        .build()
        .expect("client");
    // ~30 k prompt tokens: a long prefill on the demo model (many 512-token chunks).
    let long = json!({"prompt": "b".repeat(30_000), "options": {"max_new_tokens": 4}});
    assert!(quitter
        .post(server.url("/v1/plan"))
        .json(&long)
        .send()
        .await
        .is_err());
    let t = Instant::now();
    assert_eq!(wait_metric(&server, GONE, 1.0).await, 1.0);
    let ok = json!({"prompt": "next", "options": {"max_new_tokens": 2}});
    assert_eq!(post(&server, "/v1/plan", &ok).await.0, 200);
    assert!(
        t.elapsed() < Duration::from_secs(30),
        "the next request waited {:?}",
        t.elapsed()
    );
    server.stop().await;
}

#[tokio::test]
async fn one_documented_rule_per_limit() {
    let server = demo(ServerConfig::default()).await;
    let (max_side, max_pixels) = ("max_image_side", "max_image_pixels");
    for ((w, h), limit) in [
        ((1, 1_000_000), max_side),
        ((100_000, 100_000), max_side),
        ((i32::MAX as u32, i32::MAX as u32), max_side),
        ((5000, 5000), max_pixels),
    ] {
        let body = json!({"image": b64(&png_header(w, h)), "prompt": "go"});
        let (status, body, _) = post(&server, "/v1/plan", &body).await;
        assert_eq!(status, 413, "{w}×{h}: {body}");
        assert!(message(&body).contains(limit), "{w}×{h}: {body}");
    }
    // A data: URL must carry the field's kind of media.
    let html = "data:text/html;base64,PGgxPmhpPC9oMT4=";
    let (status, _, _) = post(&server, "/v1/plan", &json!({"image": html, "prompt": "go"})).await;
    assert_eq!(status, 415);
    // Float samples far beyond full scale are not audio.
    let loud = b64(&float_wav(&[0.1, 3e38, -0.2, 0.0]));
    let camera = b64(&png(28, 28));
    let (status, body, _) = post(
        &server,
        "/v1/plan",
        &json!({"image": camera, "audio": loud}),
    )
    .await;
    assert_eq!(status, 422, "{body}");
    assert!(message(&body).contains("not audio"), "{body}");
    // Chat: images up to --max-frames (16) pass; the 17th is 413.
    let image = |_| json!({"type": "image_url", "image_url": {"url": format!("data:image/png;base64,{}", b64(&png(28, 28)))}});
    let chat = |n: usize| {
        let mut content: Vec<Value> = (0..n).map(image).collect();
        content.push(json!({"type": "text", "text": "go"}));
        json!({"messages": [{"role": "user", "content": content}], "max_tokens": 2})
    };
    assert_eq!(post(&server, "/v1/chat/completions", &chat(9)).await.0, 200);
    let (status, body, _) = post(&server, "/v1/chat/completions", &chat(17)).await;
    assert_eq!(status, 413, "{body}");
    // Audio: the limit is per request, all clips together (60 s by default).
    let clip = json!({"type": "input_audio", "input_audio": {"data": b64(&wav_bytes(25.0, 16_000)), "format": "wav"}});
    let audio_chat = |n: usize| json!({"messages": [{"role": "user", "content": vec![clip.clone(); n]}], "max_tokens": 2});
    let (status, body, _) = post(&server, "/v1/chat/completions", &audio_chat(3)).await;
    assert_eq!(status, 413, "{body}");
    assert!(message(&body).contains("max_audio_s"), "{body}");
    assert_eq!(
        post(&server, "/v1/chat/completions", &audio_chat(2))
            .await
            .0,
        200
    );
    server.stop().await;
}
