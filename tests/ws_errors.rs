//! Garbage and limits on `/v1/stream`: every bad message gets an `error` event (validated against
//! proto/ws) or a clean close, never a crash, and the server serves the next session.

mod server_support;
mod ws_support;

use std::sync::Arc;
use std::time::Duration;

use echovla::server::ws::{close, WsLimits};
use echovla::server::{Limits, ServerConfig};
use serde_json::json;
use server_support::TestServer;
use ws_support::*;

async fn error_code(c: &mut Client) -> String {
    let e = c.until("error").await;
    e["code"].as_str().unwrap_or_default().to_string()
}

/// A frame and a short command on `c` end in a plan.
async fn plans_a_command(c: &mut Client, timestamp: f64) {
    c.frame(fixture(IMAGE), timestamp).await;
    c.command(
        "ok",
        json!({"audio_format": "wav", "options": {"max_new_tokens": 4}}),
        &fixture(SHORT),
        4096,
        Duration::ZERO,
    )
    .await;
    let (_, plan) = c.result_of("ok").await;
    assert_eq!(plan["type"], "plan", "{plan}");
}

/// A full command on a fresh session: the server still works.
async fn still_serves(base: &str, spec: Arc<WsSpec>) {
    let (mut c, _) = Client::open(base, spec).await;
    plans_a_command(&mut c, 0.0).await;
    c.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_gets_error_events_and_the_server_goes_on() {
    let server = TestServer::tiny(ServerConfig::default()).await;
    let spec = Arc::new(WsSpec::load());
    let (mut c, _) = Client::open(&server.base, spec.clone()).await;
    c.send_text("this is not JSON".into()).await;
    assert_eq!(error_code(&mut c).await, "invalid_message");
    c.send_text(r#"{"type": "teleport", "to": "mars"}"#.into())
        .await;
    assert_eq!(error_code(&mut c).await, "unknown_type");
    c.send_text(r#"{"type": "command_start", "id": "x", "audio_format": "mp3"}"#.into())
        .await;
    assert_eq!(error_code(&mut c).await, "invalid_message");
    c.send_text(r#"{"type": "command_start", "id": "x", "audio_format": "wav", "options": {"max_new_tokens": 0}}"#.into())
        .await;
    let e = c.until("error").await;
    assert_eq!(
        (e["code"].as_str(), e["id"].as_str()),
        (Some("unprocessable"), Some("x"))
    );
    c.send_binary(vec![1, 2, 3]).await;
    assert_eq!(error_code(&mut c).await, "unexpected_binary");
    // 10 MB: over the 4 MiB message limit, under the transport's cap.
    c.send_binary(vec![0x55; 10_000_000]).await;
    assert_eq!(error_code(&mut c).await, "message_too_large");
    c.send(json!({"type": "command_end", "id": "nope"})).await;
    assert_eq!(error_code(&mut c).await, "unknown_command");
    c.frame(b"\xff\xd8\xff not really a JPEG".to_vec(), 1.0)
        .await;
    let code = error_code(&mut c).await;
    assert!(
        code == "unprocessable" || code == "unsupported_media_type",
        "{code}"
    );
    // A WAV command whose bytes are not WAV.
    c.send(json!({"type": "command_start", "id": "w", "audio_format": "wav"}))
        .await;
    c.send_binary(b"OggS definitely not a RIFF header".to_vec())
        .await;
    let e = c.until("error").await;
    assert_eq!(e["id"], "w", "{e}");
    // The rest of the failed command is ignored, its end too.
    c.send_binary(vec![0; 64]).await;
    c.send(json!({"type": "command_end", "id": "w"})).await;
    c.send(json!({"type": "ping"})).await;
    assert_eq!(
        c.next().await.expect("an event")["type"],
        "pong",
        "nothing answered the leftovers"
    );
    // The session still works after all that.
    plans_a_command(&mut c, 2.0).await;
    c.close().await;
    still_serves(&server.base, spec).await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_message_over_the_transport_cap_closes_the_session_cleanly() {
    let config = ServerConfig {
        ws: WsLimits {
            max_message_bytes: 1024 * 1024,
            max_control_bytes: 1024,
            ..WsLimits::default()
        },
        ..ServerConfig::default()
    };
    let server = TestServer::tiny(config).await;
    let spec = Arc::new(WsSpec::load());
    let (mut c, _) = Client::open(&server.base, spec.clone()).await;
    c.send_text(format!(
        "{{\"type\":\"ping\",\"pad\":\"{}\"}}",
        "x".repeat(2000)
    ))
    .await;
    assert_eq!(error_code(&mut c).await, "message_too_large");
    // The server stops reading at the frame header, answers `message_too_large`, closes with 1009
    // and drops the connection: the client may see its send fail or the connection reset.
    let sent = c.try_send_binary(vec![0; 10_000_000]).await;
    let (events, end) = c.until_end().await;
    eprintln!("over the cap: send {sent:?}, events {events:?}, end {end:?}");
    assert!(
        events.iter().all(|e| e["code"] == "message_too_large"),
        "{events:?}"
    );
    assert!(
        matches!(end, Ended::Closed(Some(close::TOO_BIG)) | Ended::Dropped),
        "{end:?}"
    );
    still_serves(&server.base, spec).await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn limits_answer_with_errors_and_close_codes() {
    let config = ServerConfig {
        limits: Limits::default(),
        ws: WsLimits {
            max_sessions: 1,
            max_audio_s: 2.0,
            idle_timeout: Duration::from_secs(2),
            ..WsLimits::default()
        },
        ..ServerConfig::default()
    };
    let server = TestServer::tiny(config).await;
    let spec = Arc::new(WsSpec::load());
    let (mut first, _) = Client::open(&server.base, spec.clone()).await;
    // Audio per command: 5.3 s against a 2 s limit.
    first.frame(fixture(IMAGE), 0.0).await;
    first
        .command(
            "big",
            json!({"audio_format": "wav"}),
            &fixture(SPEECH),
            16_000,
            Duration::ZERO,
        )
        .await;
    let (_, e) = first.result_of("big").await;
    assert_eq!(
        (e["type"].as_str(), e["code"].as_str()),
        (Some("error"), Some("audio_too_long")),
        "{e}"
    );
    // One session at a time: the second is refused with 1013.
    let mut second = Client::connect(&server.base, spec.clone()).await;
    let (events, end) = second.until_end().await;
    assert_eq!(
        events.first().map(|e| e["code"].clone()),
        Some(json!("too_many_sessions"))
    );
    assert_eq!(end, Ended::Closed(Some(close::TRY_LATER)));
    // Idle: nothing for 2 s closes with 1001 after an `idle_timeout` event.
    let (events, end) = first.until_end().await;
    assert!(
        events.iter().any(|e| e["code"] == "idle_timeout"),
        "{events:?}"
    );
    assert_eq!(end, Ended::Closed(Some(close::GOING_AWAY)));
    // The slot is free again.
    tokio::time::sleep(Duration::from_millis(100)).await;
    let (c, _) = Client::open(&server.base, spec).await;
    c.close().await;
    server.stop().await;
}

#[test]
fn the_shared_definitions_are_those_of_openapi() {
    let ws: serde_json::Value = serde_json::from_slice(
        &std::fs::read(WsSpec::dir().join("common.schema.json")).expect("common"),
    )
    .expect("JSON");
    let text =
        std::fs::read_to_string(WsSpec::dir().join("../openapi.yaml")).expect("openapi.yaml");
    let openapi: serde_json::Value = serde_saphyr::from_str(&text).expect("YAML");
    let fix = |v: &serde_json::Value| -> serde_json::Value {
        serde_json::from_str(&v.to_string().replace("#/components/schemas/", "#/$defs/"))
            .expect("JSON")
    };
    for name in [
        "Usage",
        "Timings",
        "Plan",
        "Waypoint",
        "Frame",
        "ArousalReport",
        "FeatureRange",
        "EgoState",
        "PastPoint",
        "PlanTiming",
        "PlanChecks",
        "Violation",
        "KinematicLimits",
        "ClampedPlan",
    ] {
        assert_eq!(
            ws["$defs"][name],
            fix(&openapi["components"]["schemas"][name]),
            "{name}"
        );
    }
    let mut options = fix(&openapi["components"]["schemas"]["Options"]);
    for k in ["fps", "video_min_pixels", "video_max_pixels"] {
        options["properties"]
            .as_object_mut()
            .expect("properties")
            .remove(k);
    }
    assert_eq!(ws["$defs"]["Options"]["properties"], options["properties"]);
    // Every message type of the protocol has its schema.
    let spec = WsSpec::load();
    for kind in [
        "frame",
        "command_start",
        "command_end",
        "cancel",
        "ping",
        "session",
        "accepted",
        "token",
        "plan",
        "cancelled",
        "error",
        "pong",
    ] {
        let bad = json!({"type": kind, "surely_not_a_field": 1});
        assert!(
            !spec.errors(kind, &bad).is_empty(),
            "{kind} refuses unknown fields"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_overflowing_timeout_gets_an_error_event_and_the_session_goes_on() {
    let server = TestServer::tiny(ServerConfig::default()).await;
    let spec = Arc::new(WsSpec::load());
    let (mut c, _) = Client::open(&server.base, spec).await;
    // Raw text: the client-side schema check would refuse -1 before it is sent.
    for t in ["1e308", "1e20", "-1"] {
        c.send_text(format!(
            r#"{{"type": "command_start", "id": "t", "audio_format": "wav", "options": {{"timeout_s": {t}}}}}"#
        ))
        .await;
        let e = c.until("error").await;
        assert_eq!(
            (e["code"].as_str(), e["id"].as_str()),
            (Some("unprocessable"), Some("t")),
            "{e}"
        );
    }
    plans_a_command(&mut c, 0.0).await;
    c.close().await;
    server.stop().await;
}
