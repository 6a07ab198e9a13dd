//! Continuous batching seen from outside: concurrent requests are decoded together (the batch-size
//! histogram in /metrics says so) and each gets the tokens it gets alone; a request that arrives
//! while others stream joins without waiting for them; a KV budget holds sequences back.

mod server_support;

use echovla::engine::EngineConfig;
use echovla::server::ServerConfig;
use serde_json::{json, Value};
use server_support::{metric, TestServer};

fn prompts() -> Vec<String> {
    [
        "turn left",
        "stop here",
        "go straight on",
        "pull over now",
        "merge",
        "speed up a bit",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

async fn plan_text(client: &reqwest::Client, server: &TestServer, prompt: &str) -> String {
    let r = client
        .post(server.url("/v1/plan"))
        .json(&json!({"prompt": prompt, "options": {"max_new_tokens": 24, "ignore_eos": true}}))
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), 200);
    let body: Value = r.json().await.expect("JSON");
    assert_eq!(body["usage"]["completion_tokens"], 24, "{body}");
    body["text"].as_str().unwrap_or_default().to_string()
}

fn config(max_batch_size: usize, kv_cache_bytes: Option<usize>) -> ServerConfig {
    ServerConfig {
        engine: EngineConfig {
            max_batch_size,
            kv_cache_bytes,
            ..EngineConfig::default()
        },
        ..ServerConfig::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_requests_are_batched_and_each_gets_its_own_tokens() {
    let server = TestServer::tiny(config(8, None)).await;
    let client = reqwest::Client::new();
    let mut alone = Vec::new();
    for p in prompts() {
        alone.push(plan_text(&client, &server, &p).await);
    }
    let text = server.metrics().await;
    let (sum0, count0) = (
        metric(&text, "echovla_decode_batch_size_sum"),
        metric(&text, "echovla_decode_batch_size_count"),
    );
    assert_eq!(sum0, count0, "one at a time: every step had one sequence");
    let together = futures::future::join_all(prompts().into_iter().map(|p| {
        let (client, server) = (&client, &server);
        async move { plan_text(client, server, &p).await }
    }))
    .await;
    assert_eq!(
        together, alone,
        "batched decoding gives each request its own tokens"
    );
    let text = server.metrics().await;
    let (sum, count) = (
        metric(&text, "echovla_decode_batch_size_sum") - sum0,
        metric(&text, "echovla_decode_batch_size_count") - count0,
    );
    assert!(
        sum / count > 1.5,
        "steps decoded several sequences at once: {sum} sequence-steps in {count} steps"
    );
    assert!(count < 6.0 * 24.0, "fewer steps than tokens: {count}");
    // The second round found the driving prompt's system message in the prefix cache.
    assert!(
        metric(&text, "echovla_prefix_cache_hits_total") >= 6.0,
        "{text}"
    );
    assert!(metric(&text, "echovla_prefix_cache_hit_tokens_total") > 0.0);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_kv_budget_runs_sequences_one_after_another() {
    // Room for one sequence's reservation only: the others wait, and all are answered.
    let server = TestServer::tiny(config(8, Some(1))).await;
    let client = reqwest::Client::new();
    let texts = futures::future::join_all(prompts().into_iter().take(3).map(|p| {
        let (client, server) = (&client, &server);
        async move { plan_text(client, server, &p).await }
    }))
    .await;
    assert_eq!(texts.len(), 3);
    let text = server.metrics().await;
    assert_eq!(
        metric(&text, "echovla_decode_batch_size_sum"),
        metric(&text, "echovla_decode_batch_size_count"),
        "never more than one sequence per step"
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_new_request_joins_a_running_stream() {
    let server = TestServer::tiny(ServerConfig {
        limits: echovla::server::Limits {
            max_new_tokens: 4000,
            ..Default::default()
        },
        ..config(8, None)
    })
    .await;
    let client = reqwest::Client::new();
    let long = json!({"prompt": "talk", "options": {"max_new_tokens": 4000, "ignore_eos": true}});
    let mut stream = client
        .post(server.url("/v1/plan?stream=true"))
        .json(&long)
        .send()
        .await
        .expect("POST");
    assert_eq!(stream.status(), 200);
    let _ = stream.chunk().await;
    // A short request finishes while the long one is still streaming.
    plan_text(&client, &server, "stop").await;
    let text = server.metrics().await;
    assert_eq!(
        metric(&text, "echovla_in_flight"),
        1.0,
        "the long stream is still running"
    );
    drop(stream);
    server.stop().await;
}
