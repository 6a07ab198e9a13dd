//! Issue 13's overload figures: `echovla serve` on the tiny fixture model, a child process on
//! loopback (so the RSS read is the server's alone), queue of 16; 1000 plan requests at concurrency
//! 64 (half streamed), then 1000 more of which every 5th (20 %) is streamed and dropped by its client
//! after the first token. Every request has a 120 s client timeout (a hang guard). Prints, per run:
//! what the clients got, how many jobs the server finished and cancelled, and the server's RSS at
//! its baseline (after a warm-up), peak and 2 s after the run. Exits 1 when a criterion fails: a
//! status other than 200 / 429 / 503-with-Retry-After, a hung or failed request, a dropped client's
//! work not counted as `client_gone`, a finished job missing, RSS after > baseline + 10 %.
//!
//! Then the same two with clients that honour `Retry-After` (sleep, send again) until served: all
//! 1000 must end in 200 (or their planned disconnect).
//!
//! `cargo bench --bench overload` (`OVERLOAD_REQUESTS=200` for a shorter run); results in
//! `docs/reliability.md`.

#[path = "support/overload.rs"]
mod overload;
#[path = "support/rss.rs"]
mod rss;
#[path = "support/serve_process.rs"]
mod serve_process;

use std::time::{Duration, Instant};

use serde_json::json;
use serve_process::ServeProcess;

const GONE: &str = r#"echovla_cancellations_total{reason="client_gone"}"#;
const JOBS_OK: &str = r#"echovla_jobs_total{outcome="ok"}"#;

struct Run {
    name: &'static str,
    disconnect_every: Option<usize>,
    /// Times a refused client retries after `Retry-After` (0: it takes the refusal).
    retries: usize,
}

fn mb(bytes: u64) -> f64 {
    bytes as f64 / 1e6
}

fn main() {
    let requests: usize = std::env::var("OVERLOAD_REQUESTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1000);
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("no runtime: {e}");
            std::process::exit(2);
        }
    };
    let failures = runtime.block_on(bench(requests));
    if !failures.is_empty() {
        for f in &failures {
            eprintln!("FAIL: {f}");
        }
        std::process::exit(1);
    }
    println!("all criteria held");
}

async fn bench(requests: usize) -> Vec<String> {
    let model = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/models/tiny-omni"
    );
    let args = ["--model", model, "--queue-capacity", "16"];
    let server = match ServeProcess::start(&args, Duration::from_secs(120)).await {
        Ok(s) => s,
        Err(e) => return vec![e],
    };
    let body = json!({"prompt": "turn left at the junction",
                      "options": {"max_new_tokens": 24, "ignore_eos": true}});
    let cold = server.rss_bytes();
    // Warm-up at the same concurrency: first-use allocations (the runtime's and the allocator's
    // per-thread arenas, 64 connections' buffers, the batch's KV caches) belong to the baseline.
    let warm = overload::Load {
        requests: 200,
        concurrency: 64,
        stream_every: 2,
        disconnect_every: None,
        body: body.clone(),
        retries: 0,
        client_timeout: Duration::from_secs(120),
    };
    let _ = overload::run(&server.base, &warm).await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let baseline = server.rss_bytes();
    println!(
        "echovla serve (pid {}) on tiny-omni, queue 16; RSS {:.1} MB when ready, baseline {:.1} MB after a warm-up of 200 at concurrency 64",
        server.pid(),
        mb(cold),
        mb(baseline)
    );
    println!("| run | requests @ concurrency | 200 | 429/503 + Retry-After | dropped mid-stream | refusals retried | wrong | jobs ok | client_gone | time | RSS baseline / peak / after |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let mut failures = Vec::new();
    for run in [
        Run {
            name: "overload",
            disconnect_every: None,
            retries: 0,
        },
        Run {
            name: "overload, 20 % gone mid-stream",
            disconnect_every: Some(5),
            retries: 0,
        },
        Run {
            name: "overload, refused clients retry after Retry-After",
            disconnect_every: None,
            retries: 1000,
        },
        Run {
            name: "the same, 20 % gone mid-stream",
            disconnect_every: Some(5),
            retries: 1000,
        },
    ] {
        let before = server.metrics().await;
        let sampler = rss::PeakSampler::start(
            format!("/proc/{}/status", server.pid()),
            Duration::from_millis(20),
        );
        let load = overload::Load {
            requests,
            concurrency: 64,
            stream_every: 2,
            disconnect_every: run.disconnect_every,
            body: body.clone(),
            retries: run.retries,
            client_timeout: Duration::from_secs(120),
        };
        let started = Instant::now();
        let tally = overload::tally(&overload::run(&server.base, &load).await);
        let elapsed = started.elapsed();
        // Cancellation is noticed at the dropped stream's next write: give it a moment.
        let mut after_metrics = server.metrics().await;
        let until = Instant::now() + Duration::from_secs(10);
        let delta = |text: &str, series: &str| {
            overload::metric(text, series) - overload::metric(&before, series)
        };
        while delta(&after_metrics, GONE) < tally.disconnected as f64 && Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(100)).await;
            after_metrics = server.metrics().await;
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
        let after = server.rss_bytes();
        let peak = sampler.stop().await.max(after);
        let (jobs_ok, gone) = (delta(&after_metrics, JOBS_OK), delta(&after_metrics, GONE));
        println!(
            "| {} | {requests} @ 64 | {} | {} | {} | {} | {} | {jobs_ok} | {gone} | {:.1} s | {:.1} / {:.1} / {:.1} MB ({:+.1} %) |",
            run.name,
            tally.ok,
            tally.refused,
            tally.disconnected,
            tally.retried,
            tally.wrong.len(),
            elapsed.as_secs_f64(),
            mb(baseline),
            mb(peak),
            mb(after),
            (after as f64 / baseline as f64 - 1.0) * 100.0,
        );
        for w in tally.wrong.iter().take(5) {
            failures.push(format!("{}: {w}", run.name));
        }
        if tally.wrong.len() > 5 {
            failures.push(format!("{}: {} wrong in all", run.name, tally.wrong.len()));
        }
        if jobs_ok != tally.ok as f64 {
            failures.push(format!(
                "{}: {} answered 200 but the server finished {jobs_ok} jobs",
                run.name, tally.ok
            ));
        }
        if gone != tally.disconnected as f64 {
            failures.push(format!(
                "{}: {} clients dropped mid-stream, {gone} counted client_gone",
                run.name, tally.disconnected
            ));
        }
        if run.retries > 0 && tally.ok + tally.disconnected != requests {
            failures.push(format!(
                "{}: clients that retry are all served in the end: {tally:?}",
                run.name
            ));
        }
        if after as f64 > baseline as f64 * 1.10 {
            failures.push(format!(
                "{}: RSS after {:.1} MB > baseline {:.1} MB + 10 %",
                run.name,
                mb(after),
                mb(baseline)
            ));
        }
    }
    failures
}
