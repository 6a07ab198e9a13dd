//! Preprocessing off the model thread (issue 12): the server's validation stage decodes, resizes and
//! computes the log-mel features of a request's media, renders and tokenizes its prompt, on tokio's
//! blocking pool; the model's worker thread receives the prepared request and only runs the model.

mod server_support;
mod ws_support;

use std::sync::Arc;
use std::time::Duration;

use echovla::engine::metrics::{Outcome, JOBS};
use echovla::engine::WORKER_THREAD_NAME;
use echovla::pipeline::Preprocessor;
use echovla::server::ServerConfig;
use serde_json::json;
use server_support::{b64, checked_json, jpeg_bytes, metric, wav_bytes, Spec, TestServer};
use ws_support::{fixture, Client, WsSpec, IMAGE, SPEECH};

/// The preprocessor the tiny server's engine publishes (its record of threads starts empty).
fn preprocessor(server: &TestServer) -> Arc<Preprocessor> {
    server
        .engine
        .preprocessor()
        .expect("a ready engine admits work")
        .expect("the pipeline backend publishes its preprocessor")
}

#[tokio::test]
async fn media_requests_are_prepared_before_the_model_thread() {
    let spec = Spec::load();
    let server = TestServer::tiny(ServerConfig::default()).await;
    let pre = preprocessor(&server);
    assert!(pre.threads().is_empty(), "{:?}", pre.threads());
    let client = reqwest::Client::new();
    let jpeg = jpeg_bytes(320, 240);
    let wav = wav_bytes(1.0, 22_050);
    // A camera image and a spoken command at another rate (decode, resize, resample, log-mel).
    let plan = json!({
        "image": b64(&jpeg),
        "audio": b64(&wav),
        "prompt": "go",
        "options": {"max_new_tokens": 2}
    });
    let r = client
        .post(server.url("/v1/plan"))
        .json(&plan)
        .send()
        .await
        .expect("POST /v1/plan");
    let (status, body) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 200, "{body}");
    assert!(
        body["timings"]["preprocess_ms"].as_f64().unwrap_or(0.0) > 0.0,
        "{body}"
    );
    assert!(
        body["timings"]["vision_encoder_ms"].as_f64().unwrap_or(0.0) > 0.0,
        "{body}"
    );
    // The same media through the OpenAI route.
    let chat = json!({
        "messages": [{"role": "user", "content": [
            {"type": "image_url", "image_url": {"url": format!("data:image/jpeg;base64,{}", b64(&jpeg))}},
            {"type": "input_audio", "input_audio": {"data": b64(&wav), "format": "wav"}},
            {"type": "text", "text": "go"}
        ]}],
        "max_tokens": 2
    });
    let r = client
        .post(server.url("/v1/chat/completions"))
        .json(&chat)
        .send()
        .await
        .expect("POST /v1/chat/completions");
    let (status, body) = checked_json(&spec, "/v1/chat/completions", "post", r).await;
    assert_eq!(status, 200, "{body}");
    let threads = pre.threads();
    assert_eq!(
        threads.values().sum::<u64>(),
        2,
        "each request prepared once: {threads:?}"
    );
    assert!(
        !threads.contains_key(WORKER_THREAD_NAME),
        "the model's thread prepared a prompt: {threads:?}"
    );
    server.stop().await;
}

#[tokio::test]
async fn a_prompt_over_the_context_is_refused_in_validation() {
    let spec = Spec::load();
    let server = TestServer::tiny(ServerConfig {
        limits: echovla::server::Limits {
            max_context_tokens: Some(64),
            ..Default::default()
        },
        ..ServerConfig::default()
    })
    .await;
    let r = reqwest::Client::new()
        .post(server.url("/v1/plan"))
        .json(&json!({"image": b64(&jpeg_bytes(64, 48)), "prompt": "go"}))
        .send()
        .await
        .expect("POST /v1/plan");
    let (status, body) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 413, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .is_some_and(|m| m.contains("context of 64 tokens")),
        "{body}"
    );
    // Refused before the queue: the engine never saw a job.
    let metrics = server.metrics().await;
    let jobs: f64 = Outcome::ALL
        .iter()
        .map(|o| metric(&metrics, &format!("{JOBS}{{outcome=\"{}\"}}", o.as_str())))
        .sum();
    assert_eq!(jobs, 0.0, "{metrics}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_prefix_is_prepared_before_the_model_thread() {
    let server = TestServer::tiny(ServerConfig::default()).await;
    let pre = preprocessor(&server);
    let (mut c, _) = Client::open(&server.base, Arc::new(WsSpec::load())).await;
    c.frame(fixture(IMAGE), 0.0).await;
    let start = json!({"audio_format": "wav", "options": {"max_new_tokens": 4}});
    c.command("c1", start, &fixture(SPEECH), 3200, Duration::ZERO)
        .await;
    let (_, plan) = c.result_of("c1").await;
    assert_eq!(plan["type"], "plan", "{plan}");
    let threads = pre.threads();
    // The frame's prefix, prepared once: the command starts on the prefix the session holds.
    assert_eq!(threads.values().sum::<u64>(), 1, "{threads:?}");
    assert!(
        !threads.contains_key(WORKER_THREAD_NAME),
        "the model's thread prepared the prefix: {threads:?}"
    );
    c.close().await;
    server.stop().await;
}
