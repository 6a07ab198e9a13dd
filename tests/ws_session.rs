//! `/v1/stream` over a real socket on the tiny fixture model, every event validated against
//! proto/ws: a frame and a chunked spoken command give tokens then a plan, equal to the one-shot
//! `/v1/plan` answer for the same inputs; a newer command cancels a generating one; a frame that
//! arrives during a command serves the next.

mod server_support;
mod ws_support;

use std::sync::Arc;
use std::time::Duration;

use echovla::pipeline::session::ClampPolicy;
use echovla::server::ws::WsLimits;
use echovla::server::{Limits, ServerConfig};
use serde_json::json;
use server_support::TestServer;
use ws_support::*;

fn greedy(max_new_tokens: usize) -> serde_json::Value {
    json!({"max_new_tokens": max_new_tokens, "ignore_eos": true})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frame_and_chunked_command_give_tokens_then_the_one_shot_plan() {
    let server = TestServer::tiny(ServerConfig::default()).await;
    let spec = Arc::new(WsSpec::load());
    let (image, wav) = (fixture(IMAGE), fixture(SPEECH));
    let (mut c, hello) = Client::open(&server.base, spec.clone()).await;
    assert_eq!(hello["model"], "tiny-omni");
    c.frame(image.clone(), 0.0).await;
    let start = json!({"audio_format": "wav", "options": greedy(24)});
    // 100 ms of 16-bit audio per message.
    c.command("c1", start, &wav, 3200, Duration::ZERO).await;
    let accepted = c.until("accepted").await;
    assert_eq!(accepted["id"], "c1");
    let (tokens, plan) = c.result_of("c1").await;
    assert_eq!(plan["type"], "plan", "{plan}");
    assert!(!tokens.is_empty());
    assert_eq!(
        tokens,
        plan["text"].as_str().unwrap_or_default(),
        "the tokens are the text"
    );
    let stats = &plan["session"];
    assert_eq!(
        stats["rows_streamed"], 100,
        "two 2 s chunks prefilled while the audio arrived: {stats}"
    );
    assert_eq!(stats["positions_checked"], true);
    assert!(plan["latency"]["command_end_to_first_token_ms"]
        .as_f64()
        .is_some());
    let want = one_shot(&server.base, &image, &wav, &greedy(24)).await;
    same_result(&plan, &want);
    // The same command as raw PCM, and the same speech at 44.1 kHz stereo (resampled as it arrives).
    let (pcm, rate) = pcm_of(&wav);
    let start = json!({"audio_format": "pcm_s16le", "sample_rate": rate, "options": greedy(24)});
    c.command("c2", start, &pcm, 1000, Duration::ZERO).await;
    let (_, plan) = c.result_of("c2").await;
    same_result(&plan, &want);
    let stereo = fixture(SPEECH_44K);
    c.command(
        "c3",
        json!({"audio_format": "wav", "options": greedy(24)}),
        &stereo,
        4321,
        Duration::ZERO,
    )
    .await;
    let (_, plan) = c.result_of("c3").await;
    same_result(
        &plan,
        &one_shot(&server.base, &image, &stereo, &greedy(24)).await,
    );
    c.close().await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_command_cancels_the_first_mid_generation() {
    let server = TestServer::tiny(ServerConfig::default()).await;
    let spec = Arc::new(WsSpec::load());
    let (image, wav, short) = (fixture(IMAGE), fixture(SPEECH), fixture(SHORT));
    let (mut c, _) = Client::open(&server.base, spec).await;
    c.frame(image.clone(), 0.0).await;
    c.command(
        "long",
        json!({"audio_format": "wav", "options": greedy(1024)}),
        &wav,
        8000,
        Duration::ZERO,
    )
    .await;
    // Wait until it generates, then speak again.
    loop {
        let e = c.next().await.expect("events");
        if e["type"] == "token" && e["id"] == "long" {
            break;
        }
    }
    c.command(
        "next",
        json!({"audio_format": "wav", "options": greedy(16)}),
        &short,
        8000,
        Duration::ZERO,
    )
    .await;
    let mut cancelled_at = None;
    let plan = loop {
        let e = c.next().await.expect("events");
        match (e["type"].as_str(), e["id"].as_str()) {
            (Some("cancelled"), Some("long")) => cancelled_at = Some(c.events.len()),
            (Some("token"), Some("long")) => {
                assert!(
                    cancelled_at.is_none(),
                    "a token of the cancelled command after `cancelled`"
                )
            }
            (Some("plan"), Some("long")) => panic!("the cancelled command finished: {e}"),
            (Some("plan"), Some("next")) => break e,
            (Some("error"), _) => panic!("{e}"),
            _ => {}
        }
    };
    assert!(cancelled_at.is_some(), "`cancelled` for the first command");
    // The cache went back to the prefix: the second command is exactly the one-shot request.
    same_result(
        &plan,
        &one_shot(&server.base, &image, &short, &greedy(16)).await,
    );
    // `cancel` while the audio arrives.
    c.send(json!({"type": "command_start", "id": "c3", "audio_format": "wav"}))
        .await;
    c.send_binary(wav[..20_000].to_vec()).await;
    c.send(json!({"type": "cancel", "id": "c3"})).await;
    let e = c.until("cancelled").await;
    assert_eq!(e["id"], "c3");
    c.send(json!({"type": "cancel", "id": "c3"})).await;
    let e = c.until("error").await;
    assert_eq!(e["code"], "unknown_command");
    c.close().await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frame_during_a_command_serves_the_next_command() {
    let server = TestServer::tiny(ServerConfig::default()).await;
    let spec = Arc::new(WsSpec::load());
    let (first, second, wav) = (fixture(IMAGE), fixture(OTHER_IMAGE), fixture(SPEECH));
    let (mut c, _) = Client::open(&server.base, spec).await;
    c.frame(first.clone(), 0.0).await;
    c.send(
        json!({"type": "command_start", "id": "a", "audio_format": "wav", "options": greedy(12)}),
    )
    .await;
    let (head, tail) = wav.split_at(wav.len() / 2);
    c.send_binary(head.to_vec()).await;
    c.frame(second.clone(), 1.0).await;
    c.send_binary(tail.to_vec()).await;
    c.send(json!({"type": "command_end", "id": "a"})).await;
    let (_, a) = c.result_of("a").await;
    same_result(&a, &one_shot(&server.base, &first, &wav, &greedy(12)).await);
    c.command(
        "b",
        json!({"audio_format": "wav", "options": greedy(12)}),
        &wav,
        6400,
        Duration::ZERO,
    )
    .await;
    let (_, b) = c.result_of("b").await;
    same_result(
        &b,
        &one_shot(&server.base, &second, &wav, &greedy(12)).await,
    );
    assert_ne!(
        a["usage"], b["usage"],
        "the two frames have different sizes"
    );
    c.close().await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_the_log_mel_clamp_separates_a_running_clamp_session_from_the_one_shot_plan() {
    let spec = Arc::new(WsSpec::load());
    let (image, long, speech) = (fixture(IMAGE), fixture(LONG), fixture(SPEECH));
    let mut results = Vec::new();
    for policy in [ClampPolicy::Exact, ClampPolicy::Running] {
        // The 60 s clip is over the default 60 s limits of both routes.
        let config = ServerConfig {
            limits: Limits {
                max_audio_s: 90.0,
                ..Limits::default()
            },
            ws: WsLimits {
                clamp_policy: policy,
                max_audio_s: 90.0,
                ..WsLimits::default()
            },
            ..ServerConfig::default()
        };
        let server = TestServer::tiny(config).await;
        let (mut c, _) = Client::open(&server.base, spec.clone()).await;
        c.frame(image.clone(), 0.0).await;
        for (id, wav) in [("long", &long), ("speech", &speech)] {
            // 0.5 s pieces, 40 ms apart: each is encoded before the next arrives (as in real time),
            // so early chunks see only the log-mel maximum of the audio so far.
            let pace = Duration::from_millis(40);
            c.command(
                id,
                json!({"audio_format": "wav", "options": greedy(24)}),
                wav,
                16_000,
                pace,
            )
            .await;
            let (_, plan) = c.result_of(id).await;
            let want = one_shot(&server.base, &image, wav, &greedy(24)).await;
            results.push((policy, id, plan, want));
        }
        c.close().await;
        server.stop().await;
    }
    for (policy, id, plan, want) in &results {
        let stats = &plan["session"];
        eprintln!(
            "{policy:?} {id}: {stats}; same text as one-shot: {}",
            plan["text"] == want["text"]
        );
        let stale = stats["chunks_stale"].as_u64().unwrap_or(0);
        match policy {
            // Stale chunks are re-encoded and re-prefilled (while the audio arrives, or at the end):
            // always the one-shot result.
            ClampPolicy::Exact => {
                same_result(plan, want);
                assert_eq!(stats["chunks_reencoded"], stats["chunks_stale"]);
            }
            // Kept: any difference needs stale chunks to explain it.
            ClampPolicy::Running => {
                assert_eq!(stats["chunks_reencoded"], 0);
                assert_eq!(stats["rows_redone"], 0);
                if stale == 0 {
                    same_result(plan, want);
                }
            }
        }
    }
    let stat = |policy: ClampPolicy, id: &str, field: &str| {
        results
            .iter()
            .find(|r| r.0 == policy && r.1 == id)
            .map(|r| r.2["session"][field].as_u64().unwrap_or(0))
    };
    assert!(
        stat(ClampPolicy::Running, "long", "chunks_stale") > Some(0),
        "the 60 s clip has stale chunks"
    );
    assert!(
        stat(ClampPolicy::Exact, "long", "chunks_refreshed") > Some(0),
        "re-encoded as the maximum rose"
    );
    assert_eq!(
        stat(ClampPolicy::Running, "speech", "chunks_stale"),
        Some(0),
        "the 5 s clip has none"
    );
}
