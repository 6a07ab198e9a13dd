//! Issue 13 over real sockets: plan requests need a command (and a camera for speech), server faults
//! are 500 and counted as such, the WebSocket deadline reaches clients as `deadline_exceeded`, the
//! optional API key and CORS, an overload at concurrency 64 against a queue of 16, and a shutdown
//! that closes WebSocket sessions with 1001.

#[path = "../benches/support/overload.rs"]
mod overload;
mod server_support;
mod ws_support;

use std::sync::Arc;
use std::time::{Duration, Instant};

use echovla::engine::EngineConfig;
use echovla::server::ws::close;
use echovla::server::{ApiKey, Limits, ServerConfig};
use reqwest::multipart::Form;
use serde_json::{json, Value};
use server_support::{
    b64, checked_json, load_tiny_omni, metric, scripted, wait_metric, wav_bytes, Spec, TestServer,
};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use ws_support::{fixture, Client, Ended, WsSpec, IMAGE, SHORT};

fn message(body: &Value) -> &str {
    body["error"]["message"].as_str().unwrap_or_default()
}

#[tokio::test]
async fn a_plan_needs_a_command_and_speech_needs_a_camera() {
    let spec = Spec::load();
    let server = TestServer::start(ServerConfig::default(), scripted(2, Duration::ZERO)).await;
    server.wait_ready().await;
    let client = reqwest::Client::new();
    let post_json = |body: Value| client.post(server.url("/v1/plan")).json(&body).send();
    // `{}` used to be planned from the system prompt alone (200).
    for body in [
        json!({}),
        json!({"options": {"max_new_tokens": 2}}),
        json!({"system": "be brief"}),
    ] {
        let r = post_json(body.clone()).await.expect("POST");
        let (status, err) = checked_json(&spec, "/v1/plan", "post", r).await;
        assert_eq!(status, 422, "{body}: {err}");
        assert!(message(&err).contains("needs a command"), "{body}: {err}");
    }
    let form = Form::new().text("options", r#"{"max_new_tokens": 2}"#);
    let r = client
        .post(server.url("/v1/plan"))
        .multipart(form)
        .send()
        .await
        .expect("POST");
    let (status, err) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 422, "{err}");
    assert!(message(&err).contains("needs a command"), "{err}");
    // Speech without a camera.
    let wav = wav_bytes(0.5, 16_000);
    let r = post_json(json!({"audio": b64(&wav)})).await.expect("POST");
    let (status, err) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 422, "{err}");
    assert!(message(&err).contains("needs the camera"), "{err}");
    // The documented text-only mode: a prompt and no audio.
    let r = post_json(json!({"prompt": "go", "options": {"max_new_tokens": 2}}))
        .await
        .expect("POST");
    let (status, ok) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 200, "{ok}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_fault_is_500_and_counted_as_a_server_error() {
    // The scripted backend has no streaming sessions: a session step sent to it is the server's
    // fault (it used to be reported as the client's `unprocessable`).
    let server = TestServer::start(ServerConfig::default(), scripted(2, Duration::ZERO)).await;
    server.wait_ready().await;
    let (mut c, _) = Client::open(&server.base, Arc::new(WsSpec::load())).await;
    c.frame(fixture(IMAGE), 0.0).await;
    let e = c.until("error").await;
    assert_eq!(e["code"], "internal_error", "{e}");
    c.close().await;
    let text = server.metrics().await;
    assert!(
        metric(&text, r#"echovla_jobs_total{outcome="server_error"}"#) >= 1.0,
        "{text}"
    );
    assert_eq!(
        metric(&text, r#"echovla_jobs_total{outcome="client_error"}"#),
        0.0,
        "{text}"
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_websocket_command_past_its_deadline_is_deadline_exceeded() {
    let server = TestServer::tiny(ServerConfig::default()).await;
    let spec = Arc::new(WsSpec::load());
    let (mut c, _) = Client::open(&server.base, spec).await;
    c.frame(fixture(IMAGE), 0.0).await;
    c.command(
        "late",
        json!({"audio_format": "wav", "options": {"timeout_s": 0.001, "max_new_tokens": 4}}),
        &fixture(SHORT),
        4096,
        Duration::ZERO,
    )
    .await;
    let (_, end) = c.result_of("late").await;
    assert_eq!(
        (end["type"].as_str(), end["code"].as_str()),
        (Some("error"), Some("deadline_exceeded")),
        "{end}"
    );
    c.close().await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_api_key_guards_every_route_but_health() {
    let config = ServerConfig {
        api_key: ApiKey::new(Some("s3cret")),
        cors_origins: vec!["https://dash.example.com".into()],
        ..ServerConfig::default()
    };
    let server = TestServer::start(config, scripted(2, Duration::ZERO)).await;
    let client = reqwest::Client::new();
    let health = client.get(server.url("/health")).send().await.expect("GET");
    assert_eq!(health.status(), 200);
    let plan = json!({"prompt": "go", "options": {"max_new_tokens": 2}});
    for (method, path) in [
        ("GET", "/ready"),
        ("GET", "/metrics"),
        ("GET", "/v1/models"),
        ("POST", "/v1/plan"),
        ("POST", "/v1/chat/completions"),
        ("GET", "/no/such/route"),
    ] {
        for auth in [
            None,
            Some("Bearer wrong"),
            Some("Basic s3cret"),
            Some("Bearer s3cre"),
        ] {
            let mut req = match method {
                "GET" => client.get(server.url(path)),
                _ => client.post(server.url(path)).json(&plan),
            };
            if let Some(a) = auth {
                req = req.header("authorization", a);
            }
            let r = req.send().await.expect("request");
            assert_eq!(r.status(), 401, "{method} {path} with {auth:?}");
            assert_eq!(r.headers()["www-authenticate"], "Bearer");
            let body: Value = r.json().await.expect("a JSON body");
            assert_eq!(body["error"]["code"], "unauthorized", "{body}");
        }
    }
    wait_ready_with(&server, "Bearer s3cret").await;
    let r = client
        .post(server.url("/v1/plan"))
        .header("authorization", "Bearer s3cret")
        .json(&plan)
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), 200);
    // The WebSocket upgrade too.
    let url = format!("{}/v1/stream", server.base.replacen("http://", "ws://", 1));
    match tokio_tungstenite::connect_async(&url).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            assert_eq!(response.status().as_u16(), 401)
        }
        other => panic!(
            "an upgrade without the key must be refused: {:?}",
            other.map(|r| r.1)
        ),
    }
    let mut request = url.as_str().into_client_request().expect("a ws request");
    request.headers_mut().insert(
        "authorization",
        "Bearer s3cret".parse().expect("a header value"),
    );
    let (socket, response) = tokio_tungstenite::connect_async(request)
        .await
        .expect("the upgrade with the key");
    assert_eq!(response.status().as_u16(), 101);
    drop(socket);
    // A browser's preflight carries no credentials: answered by CORS for the configured origin.
    let r = client
        .request(reqwest::Method::OPTIONS, server.url("/v1/plan"))
        .header("origin", "https://dash.example.com")
        .header("access-control-request-method", "POST")
        .header(
            "access-control-request-headers",
            "authorization, content-type",
        )
        .send()
        .await
        .expect("OPTIONS");
    assert!(r.status().is_success(), "{}", r.status());
    assert_eq!(
        r.headers()["access-control-allow-origin"],
        "https://dash.example.com"
    );
    let r = client
        .request(reqwest::Method::OPTIONS, server.url("/v1/plan"))
        .header("origin", "https://evil.example.com")
        .header("access-control-request-method", "POST")
        .send()
        .await
        .expect("OPTIONS");
    assert!(!r.headers().contains_key("access-control-allow-origin"));
    server.stop().await;
}

#[tokio::test]
async fn cors_is_off_and_no_key_is_needed_by_default() {
    let server = TestServer::start(ServerConfig::default(), scripted(2, Duration::ZERO)).await;
    server.wait_ready().await;
    let r = reqwest::Client::new()
        .get(server.url("/v1/models"))
        .header("origin", "https://dash.example.com")
        .send()
        .await
        .expect("GET");
    assert_eq!(r.status(), 200);
    assert!(!r.headers().contains_key("access-control-allow-origin"));
    server.stop().await;
}

const GONE: &str = r#"echovla_cancellations_total{reason="client_gone"}"#;

fn queue_of_16() -> ServerConfig {
    ServerConfig {
        engine: EngineConfig {
            queue_capacity: 16,
            ..EngineConfig::default()
        },
        ..ServerConfig::default()
    }
}

/// 100 requests at concurrency 64 (half streamed), every one with a 60 s client timeout.
fn overload_of_100(body: Value, disconnect_every: Option<usize>) -> overload::Load {
    overload::Load {
        requests: 100,
        concurrency: 64,
        stream_every: 2,
        disconnect_every,
        body,
        retries: 0,
        client_timeout: Duration::from_secs(60),
    }
}

/// What every overload must leave behind: nothing queued or running, and a normal answer.
async fn assert_recovered(server: &TestServer) {
    let text = server.metrics().await;
    assert_eq!(metric(&text, "echovla_queue_depth"), 0.0, "{text}");
    assert_eq!(
        wait_metric_at_most(server, "echovla_in_flight", 0.0).await,
        0.0
    );
    let r = reqwest::Client::new()
        .post(server.url("/v1/plan"))
        .json(&json!({"prompt": "turn left", "options": {"max_new_tokens": 4}}))
        .send()
        .await
        .expect("the server still answers");
    let (status, body) = checked_json(&Spec::load(), "/v1/plan", "post", r).await;
    assert_eq!(status, 200, "after the overload: {body}");
    assert!(body["plan"].is_object(), "{body}");
}

fn assert_only_ok_or_refused(tally: &overload::Tally) {
    assert!(
        tally.wrong.is_empty(),
        "only 200 or 429/503 with Retry-After, none hung:\n{}",
        tally.wrong.join("\n")
    );
    // At least a full queue is served (the running one too, once the worker has taken it).
    assert!(tally.ok + tally.disconnected >= 16, "{tally:?}");
    assert!(
        tally.refused >= 1,
        "64 at once overflow a queue of 16: {tally:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_overload_is_answered_200_or_429_503_with_retry_after() {
    // 20 tokens at 2 ms: ~40 ms a request, so 64 at once overflow a queue of 16.
    let server = TestServer::start(queue_of_16(), scripted(20, Duration::from_millis(2))).await;
    server.wait_ready().await;
    let started = Instant::now();
    let load = overload_of_100(
        json!({"prompt": "go", "options": {"max_new_tokens": 20}}),
        None,
    );
    let tally = overload::tally(&overload::run(&server.base, &load).await);
    eprintln!("overload (scripted): {tally:?} in {:?}", started.elapsed());
    assert_only_ok_or_refused(&tally);
    assert_eq!(tally.ok + tally.refused, 100);
    assert_recovered(&server).await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_overload_of_the_tiny_model_is_answered_and_the_server_recovers() {
    let server = TestServer::start(queue_of_16(), load_tiny_omni).await;
    server.wait_ready().await;
    let started = Instant::now();
    let body = json!({"prompt": "go", "options": {"max_new_tokens": 24, "ignore_eos": true}});
    let tally = overload::tally(&overload::run(&server.base, &overload_of_100(body, None)).await);
    eprintln!(
        "overload (tiny model): {tally:?} in {:?}",
        started.elapsed()
    );
    assert_only_ok_or_refused(&tally);
    assert_eq!(tally.ok + tally.refused, 100);
    assert_recovered(&server).await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn clients_gone_mid_stream_under_overload_are_cancelled_and_nothing_else_is_lost() {
    // 50 tokens at 4 ms: a client gone after its first token leaves ~200 ms of work to cancel.
    let server = TestServer::start(queue_of_16(), scripted(50, Duration::from_millis(4))).await;
    server.wait_ready().await;
    let body = json!({"prompt": "go", "options": {"max_new_tokens": 50}});
    // Every 5th request (20 %) is streamed and dropped after its first token.
    let outcomes = overload::run(&server.base, &overload_of_100(body, Some(5))).await;
    let tally = overload::tally(&outcomes);
    eprintln!("overload with disconnects: {tally:?}");
    assert_only_ok_or_refused(&tally);
    assert_eq!(tally.ok + tally.refused + tally.disconnected, 100);
    assert!(tally.disconnected >= 1, "some were admitted: {tally:?}");
    // Each one's work is stopped and counted, and only theirs.
    let gone = wait_metric(&server, GONE, tally.disconnected as f64).await;
    assert_eq!(gone, tally.disconnected as f64, "{tally:?}");
    let text = server.metrics().await;
    assert_eq!(
        metric(&text, r#"echovla_jobs_total{outcome="ok"}"#),
        tally.ok as f64,
        "every admitted request that was not dropped completed: {text}"
    );
    assert_recovered(&server).await;
    server.stop().await;
}

/// Issue 13: the pipeline kept its own `MediaLimits::default()` (120 s of audio) that `serve`'s flags
/// never reached, so `--max-audio-s 300` was silently capped at 120 s on the model thread. The
/// served limit is now the one the pipeline applies, in both directions.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_served_audio_limit_is_the_one_the_model_thread_applies() {
    let config = ServerConfig {
        limits: Limits {
            max_audio_s: 300.0,
            ..Limits::default()
        },
        ..ServerConfig::default()
    };
    let server = TestServer::tiny(config).await;
    let spec = Spec::load();
    let client = reqwest::Client::new();
    let camera = b64(&fixture(IMAGE));
    for (duration_s, want) in [(130.0, 200), (310.0, 413)] {
        let body = json!({"audio": b64(&wav_bytes(duration_s, 16_000)), "image": camera,
                          "options": {"max_new_tokens": 2}});
        let r = client
            .post(server.url("/v1/plan"))
            .json(&body)
            .send()
            .await
            .expect("POST");
        let (status, answer) = checked_json(&spec, "/v1/plan", "post", r).await;
        assert_eq!(status, want, "{duration_s} s of audio: {answer}");
        if want == 413 {
            assert!(message(&answer).contains("max_audio_s"), "{answer}");
        }
    }
    server.stop().await;
}

/// What `scripts/schemathesis.sh` found, answered as proto/openapi.yaml documents: a repetition
/// penalty outside [1e-6, 1e6] is 422 (5e-324 used to become an f32 0, 1.8e308 a 400), a
/// `max_tokens` of 0 is refused even beside a valid `max_completion_tokens` (it used to pass), and a
/// null `model` is the served model.
#[tokio::test]
async fn what_schemathesis_found_is_answered_as_documented() {
    let spec = Spec::load();
    let server = TestServer::start(ServerConfig::default(), scripted(2, Duration::ZERO)).await;
    server.wait_ready().await;
    let client = reqwest::Client::new();
    let user = json!([{"role": "user", "content": "go"}]);
    let cases = [
        (
            "/v1/plan",
            json!({"prompt": "go", "options": {"repetition_penalty": 5e-324}}),
            422,
        ),
        (
            "/v1/plan",
            json!({"prompt": "go", "options": {"repetition_penalty": 1.7976931348623155e308}}),
            422,
        ),
        (
            "/v1/plan",
            json!({"prompt": "go", "options": {"repetition_penalty": 1e-6, "max_new_tokens": 2}}),
            200,
        ),
        (
            "/v1/chat/completions",
            json!({"messages": user, "repetition_penalty": 5e-324}),
            422,
        ),
        (
            "/v1/chat/completions",
            json!({"messages": user, "max_tokens": 0, "max_completion_tokens": 1}),
            422,
        ),
        (
            "/v1/chat/completions",
            json!({"messages": user, "max_completion_tokens": 0, "max_tokens": 1}),
            422,
        ),
        (
            "/v1/chat/completions",
            json!({"messages": user, "model": null, "max_tokens": 2}),
            200,
        ),
    ];
    for (path, body, want) in cases {
        let r = client
            .post(server.url(path))
            .json(&body)
            .send()
            .await
            .expect("POST");
        let (status, answer) = checked_json(&spec, path, "post", r).await;
        assert_eq!(status, want, "{path} {body}: {answer}");
    }
    server.stop().await;
}

/// Loads the tiny model from a copy, then deletes the copy before any request: the weights are read
/// into memory at load (no mapping of the files is kept) and nothing reads the directory again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_checkpoint_directory_vanishing_after_load_harms_no_request() {
    let tmp = tempfile::tempdir().expect("a temp dir");
    let dir = tmp.path().join("tiny-omni");
    std::fs::create_dir(&dir).expect("mkdir");
    for entry in std::fs::read_dir(server_support::tiny_omni_dir()).expect("the fixture") {
        let entry = entry.expect("a fixture entry");
        std::fs::copy(entry.path(), dir.join(entry.file_name())).expect("copy");
    }
    let model = dir.to_string_lossy().to_string();
    let load = move || {
        let pipeline = echovla::pipeline::Pipeline::load(
            &model,
            &candle_core::Device::Cpu,
            &Default::default(),
        )
        .map_err(|e| e.to_string())?;
        echovla::engine::PipelineBackend::new(pipeline).map_err(|e| e.to_string())
    };
    let server = TestServer::start(ServerConfig::default(), load).await;
    server.wait_ready().await;
    tmp.close().expect("the checkpoint directory is removed");
    assert!(!dir.exists());
    #[cfg(target_os = "linux")]
    {
        let maps = std::fs::read_to_string("/proc/self/maps").expect("/proc/self/maps");
        let dir = dir.to_string_lossy();
        assert!(
            !maps.lines().any(|l| l.contains(dir.as_ref())),
            "no mapping of the checkpoint's files outlives the load:\n{maps}"
        );
    }
    // Every tower and every request path: text plan, speech + camera plan, streamed plan, chat
    // with an image, the model list, a WebSocket session.
    let spec = Spec::load();
    let client = reqwest::Client::new();
    let plans = [
        json!({"prompt": "turn left", "options": {"max_new_tokens": 4}}),
        json!({"audio": b64(&fixture(SHORT)), "image": b64(&fixture(IMAGE)),
               "options": {"max_new_tokens": 4}}),
    ];
    for body in plans {
        let r = client
            .post(server.url("/v1/plan"))
            .json(&body)
            .send()
            .await
            .expect("POST");
        let (status, answer) = checked_json(&spec, "/v1/plan", "post", r).await;
        assert_eq!(status, 200, "{answer}");
    }
    let r = client
        .post(server.url("/v1/plan?stream=true"))
        .json(&json!({"prompt": "stop", "options": {"max_new_tokens": 4}}))
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), 200);
    let text = r.text().await.expect("the stream");
    assert!(text.contains("event: plan"), "{text}");
    let image = format!("data:image/png;base64,{}", b64(&fixture(IMAGE)));
    let chat = json!({"model": "tiny-omni", "messages": [{"role": "user", "content": [
        {"type": "text", "text": "what is ahead?"},
        {"type": "image_url", "image_url": {"url": image}}]}], "max_tokens": 4});
    let r = client
        .post(server.url("/v1/chat/completions"))
        .json(&chat)
        .send()
        .await
        .expect("POST");
    let (status, answer) = checked_json(&spec, "/v1/chat/completions", "post", r).await;
    assert_eq!(status, 200, "{answer}");
    let r = client
        .get(server.url("/v1/models"))
        .send()
        .await
        .expect("GET");
    assert_eq!(r.status(), 200);
    let (mut ws, _) = Client::open(&server.base, Arc::new(WsSpec::load())).await;
    ws.frame(fixture(IMAGE), 0.0).await;
    ws.command(
        "after",
        json!({"audio_format": "wav", "options": {"max_new_tokens": 4}}),
        &fixture(SHORT),
        4096,
        Duration::ZERO,
    )
    .await;
    let (_, end) = ws.result_of("after").await;
    assert_eq!(end["type"], "plan", "{end}");
    ws.close().await;
    server.stop().await;
}

async fn wait_metric_at_most(server: &TestServer, series: &str, at_most: f64) -> f64 {
    let until = Instant::now() + Duration::from_secs(10);
    loop {
        let v = metric(&server.metrics().await, series);
        if v <= at_most || Instant::now() > until {
            return v;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_drains_http_and_closes_websockets_going_away() {
    let config = ServerConfig {
        drain_timeout: Duration::from_secs(20),
        ..ServerConfig::default()
    };
    let mut server = TestServer::tiny(config).await;
    let (mut ws, _) = Client::open(&server.base, Arc::new(WsSpec::load())).await;
    // Three requests in flight (one running, two queued) when the signal comes.
    let client = reqwest::Client::new();
    let in_flight: Vec<_> = (0..3)
        .map(|_| {
            let r = client
                .post(server.url("/v1/plan"))
                .json(&json!({"prompt": "go", "options": {"max_new_tokens": 50}}))
                .send();
            tokio::spawn(r)
        })
        .collect();
    // All three admitted (running or queued) before the signal: one still on its way would be
    // refused as shutting_down (503), which is right, but not what this test is about.
    let until = Instant::now() + Duration::from_secs(20);
    while Instant::now() < until {
        let text = server.metrics().await;
        if metric(&text, "echovla_in_flight") + metric(&text, "echovla_queue_depth") >= 3.0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    server.signal_stop();
    for r in in_flight {
        let r = r.await.expect("no panic").expect("answered, not dropped");
        assert_eq!(r.status(), 200, "drained, not cancelled");
    }
    let (_, end) = ws.until_end().await;
    assert_eq!(end, Ended::Closed(Some(close::GOING_AWAY)));
    server.stop().await;
}

/// `/ready` with credentials.
async fn wait_ready_with(server: &TestServer, authorization: &str) {
    let client = reqwest::Client::new();
    let until = Instant::now() + Duration::from_secs(60);
    while Instant::now() < until {
        let r = client
            .get(server.url("/ready"))
            .header("authorization", authorization)
            .send()
            .await;
        if r.is_ok_and(|r| r.status() == 200) {
            return;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("the server did not become ready");
}
