//! Cancellation seen from outside: a client that disconnects mid-generation stops the work (visible
//! in /metrics), a deadline answers 504, and shutdown drains then cancels what is still running.

mod server_support;

use std::time::{Duration, Instant};

use echovla::server::{Limits, ServerConfig};
use serde_json::json;
use server_support::{checked_json, metric, parse_sse, wait_metric, Scripted, Spec, TestServer};

const GONE: &str = r#"echovla_cancellations_total{reason="client_gone"}"#;

fn long_generation() -> ServerConfig {
    ServerConfig {
        limits: Limits {
            max_new_tokens: 20_000,
            ..Limits::default()
        },
        ..ServerConfig::default()
    }
}

#[tokio::test]
async fn a_client_disconnecting_mid_stream_cancels_the_generation() {
    let spec = Spec::load();
    let server = TestServer::tiny(long_generation()).await;
    let client = reqwest::Client::new();
    let body =
        json!({"prompt": "keep talking", "options": {"max_new_tokens": 20000, "ignore_eos": true}});
    let mut r = client
        .post(server.url("/v1/plan?stream=true"))
        .json(&body)
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), 200);
    let mut seen = String::new();
    while !seen.contains("event: token") {
        let chunk = r
            .chunk()
            .await
            .expect("a chunk")
            .expect("the stream goes on");
        seen.push_str(&String::from_utf8_lossy(&chunk));
    }
    drop(r);
    assert_eq!(
        wait_metric(&server, GONE, 1.0).await,
        1.0,
        "the disconnect was noticed"
    );
    let text = server.metrics().await;
    assert_eq!(
        metric(&text, r#"echovla_jobs_total{outcome="cancelled"}"#),
        1.0
    );
    let generated = metric(&text, "echovla_generated_tokens_total");
    assert!(
        generated < 20_000.0,
        "the work stopped early: {generated} tokens"
    );
    assert_eq!(metric(&text, "echovla_in_flight"), 0.0);

    // The worker is free again.
    let r = client
        .post(server.url("/v1/plan"))
        .json(&json!({"prompt": "next", "options": {"max_new_tokens": 2}}))
        .send()
        .await
        .expect("POST");
    assert_eq!(checked_json(&spec, "/v1/plan", "post", r).await.0, 200);
    server.stop().await;
}

#[tokio::test]
async fn a_client_giving_up_on_a_plain_request_cancels_it() {
    let server = TestServer::start(ServerConfig::default(), || {
        Ok(Scripted {
            tokens: 2000,
            delay: Duration::from_millis(2),
        })
    })
    .await;
    server.wait_ready().await;
    let client = reqwest::Client::builder()
        .timeout(Duration::from_millis(300))
        .build()
        .expect("a client");
    let started = Instant::now();
    let result = client
        .post(server.url("/v1/plan"))
        .json(&json!({"prompt": "go"}))
        .send()
        .await;
    assert!(result.is_err(), "the client timed out");
    assert_eq!(wait_metric(&server, GONE, 1.0).await, 1.0);
    let generated = metric(&server.metrics().await, "echovla_generated_tokens_total");
    assert!(
        generated < 2000.0,
        "stopped after {generated} tokens, {:?} after the request",
        started.elapsed()
    );
    server.stop().await;
}

#[tokio::test]
async fn a_deadline_answers_504() {
    let spec = Spec::load();
    let server = TestServer::start(ServerConfig::default(), || {
        Ok(Scripted {
            tokens: 2000,
            delay: Duration::from_millis(2),
        })
    })
    .await;
    server.wait_ready().await;
    let r = reqwest::Client::new()
        .post(server.url("/v1/plan"))
        .json(&json!({"prompt": "go", "options": {"timeout_s": 0.2}}))
        .send()
        .await
        .expect("POST");
    let (status, err) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(
        (status, err["error"]["code"].as_str()),
        (504, Some("deadline_exceeded"))
    );
    // The worker records the cancellation when it next looks at the job, just after the answer.
    let deadline = r#"echovla_cancellations_total{reason="deadline"}"#;
    assert_eq!(wait_metric(&server, deadline, 1.0).await, 1.0);
    server.stop().await;
}

#[tokio::test]
async fn shutdown_drains_then_cancels_what_still_runs() {
    let spec = Spec::load();
    let config = ServerConfig {
        drain_timeout: Duration::from_millis(300),
        ..ServerConfig::default()
    };
    let mut server = TestServer::start(config, || {
        Ok(Scripted {
            tokens: 5000,
            delay: Duration::from_millis(2),
        })
    })
    .await;
    server.wait_ready().await;
    let mut r = reqwest::Client::new()
        .post(server.url("/v1/plan?stream=true"))
        .json(&json!({"prompt": "go"}))
        .send()
        .await
        .expect("POST");
    let first = r.chunk().await.expect("a chunk").expect("a first event");
    let mut body = String::from_utf8_lossy(&first).to_string();
    let signalled = Instant::now();
    server.signal_stop();
    while let Some(chunk) = r.chunk().await.expect("the stream ends cleanly") {
        body.push_str(&String::from_utf8_lossy(&chunk));
    }
    let drained_after = signalled.elapsed();
    assert!(
        drained_after >= Duration::from_millis(250),
        "in-flight work had its drain time: {drained_after:?}"
    );
    assert!(
        drained_after < Duration::from_secs(5),
        "then it was cancelled: {drained_after:?}"
    );
    let events = parse_sse(&body);
    spec.validate_sse("/v1/plan", "post", &events);
    let last = events.last().expect("events");
    assert_eq!(last.event, "error");
    assert!(last.data.contains("shutting_down"), "{}", last.data);
    assert_eq!(
        server.engine.state(),
        echovla::engine::EngineState::Draining
    );
    server.stop().await;
}
