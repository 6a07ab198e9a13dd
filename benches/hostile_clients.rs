//! The hostile-client probes of issue 20 against a real server on the mid-size model (loopback only,
//! every loop bounded): while they run, `/health` is polled every 20 ms and the process's RSS sampled
//! every 50 ms. Prints the time each probe took to be refused or cleaned up, the worst `/health`
//! latency, and RSS at the start, at its peak and at the end.
//!
//! `cargo bench --bench hostile_clients`; results in `docs/reliability.md`.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use echovla::server::ServerConfig;
use serde_json::{json, Value};
use tokio::io::AsyncWriteExt;
use tokio::net::TcpStream;

#[path = "support/mid.rs"]
mod mid;
#[path = "support/rss.rs"]
mod rss;

fn rss_bytes() -> u64 {
    rss::rss_of("/proc/self/status")
}

/// Some ordinary words, so that the real tokenizer sees text (≈ 4–5 bytes a token).
fn prose(bytes: usize) -> String {
    let words = [
        "turn", "left", "at", "the", "next", "junction", "slowly", "please", "watch", "cyclist",
        "merge", "lane", "keep", "distance", "signal", "ahead", "stop", "light",
    ];
    let mut s = String::new();
    let mut i = 0usize;
    while s.len() < bytes {
        s.push_str(words[(i * 7 + i / 3) % words.len()]);
        s.push(' ');
        i += 1;
    }
    s.truncate(bytes);
    s
}

async fn post(client: &reqwest::Client, url: &str, body: &Value) -> Result<(u16, Value), String> {
    let r = client
        .post(url)
        .json(body)
        .send()
        .await
        .map_err(|e| e.to_string())?;
    let status = r.status().as_u16();
    Ok((status, r.json().await.unwrap_or(Value::Null)))
}

/// Posts with a client that gives up after `after`; then how long until a short request is answered.
async fn disconnect_then_next(base: &str, body: &Value, after: Duration) -> (f64, u16) {
    let quitter = reqwest::Client::builder()
        .timeout(after)
        .build()
        .expect("client");
    let _ = post(&quitter, &format!("{base}/v1/plan"), body).await;
    let t = Instant::now();
    let next = json!({"prompt": "next", "options": {"max_new_tokens": 2}});
    let status = post(&reqwest::Client::new(), &format!("{base}/v1/plan"), &next)
        .await
        .map(|r| r.0)
        .unwrap_or(0);
    (t.elapsed().as_secs_f64(), status)
}

fn main() {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    runtime.block_on(async move {
        let config = ServerConfig::default();
        let header_timeout = config.limits.header_timeout;
        let server = mid::MidServer::start(config).await;
        let base = server.base.clone();
        let addr = base.trim_start_matches("http://").to_string();
        let baseline = rss_bytes();
        println!("mid-size model ready; RSS {:.2} GB", baseline as f64 / 1e9);

        // Watchers: /health latency and RSS, until told to stop.
        let done = Arc::new(AtomicBool::new(false));
        let worst_health_us = Arc::new(AtomicU64::new(0));
        let health = {
            let (done, worst, url) = (done.clone(), worst_health_us.clone(), format!("{base}/health"));
            tokio::spawn(async move {
                let client = reqwest::Client::new();
                let mut polls = 0u64;
                while !done.load(Ordering::Relaxed) {
                    let t = Instant::now();
                    let ok = client.get(&url).send().await.is_ok_and(|r| r.status() == 200);
                    let us = if ok { t.elapsed().as_micros() as u64 } else { u64::MAX };
                    worst.fetch_max(us, Ordering::Relaxed);
                    polls += 1;
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
                polls
            })
        };
        let rss = rss::PeakSampler::start("/proc/self/status".into(), Duration::from_millis(50));

        let client = reqwest::Client::new();
        let plan = format!("{base}/v1/plan");
        println!("| probe | outcome | time |");
        println!("|---|---|---|");
        // 1. A 65,536-byte prompt (the text limit), client gone after 3 s: prefill cancelled.
        let long = json!({"prompt": prose(65_536), "options": {"max_new_tokens": 4}});
        let (next_s, status) = disconnect_then_next(&base, &long, Duration::from_secs(3)).await;
        println!("| 65,536-byte prompt, client gone after 3 s | next request {status} | {next_s:.2} s after the disconnect |");
        // 2. Pixel options past the server's limit.
        let t = Instant::now();
        let r = post(&client, &plan, &json!({"prompt": "go", "options": {"min_pixels": 16_777_216u64, "max_pixels": 16_777_216u64}})).await;
        println!("| min_pixels = max_pixels = 16777216 | {} | {:.1} ms |", r.map(|r| r.0).unwrap_or(0), t.elapsed().as_secs_f64() * 1e3);
        // 3. An overflowing timeout.
        let t = Instant::now();
        let r = post(&client, &plan, &json!({"prompt": "go", "options": {"timeout_s": 1e308}})).await;
        println!("| timeout_s = 1e308 | {} | {:.1} ms |", r.map(|r| r.0).unwrap_or(0), t.elapsed().as_secs_f64() * 1e3);
        // 4. 200 idle sockets and 20 dribbling heads: all closed by the header timeout.
        let t = Instant::now();
        let mut sockets = Vec::new();
        for _ in 0..200 {
            if let Ok(s) = TcpStream::connect(&addr).await {
                sockets.push(s);
            }
        }
        for s in sockets.iter_mut().take(20) {
            let _ = s.write_all(b"POST /v1/plan HTTP/1.1\r\n").await;
        }
        let mut closed = 0;
        for s in &mut sockets {
            let mut buf = [0u8; 64];
            let left = (header_timeout + Duration::from_secs(3)).saturating_sub(t.elapsed());
            if let Ok(Ok(0) | Err(_)) =
                tokio::time::timeout(left, tokio::io::AsyncReadExt::read(s, &mut buf)).await
            {
                closed += 1;
            }
        }
        println!("| 200 idle + 20 slow-header sockets | {closed}/{} closed by the server | {:.1} s |", sockets.len(), t.elapsed().as_secs_f64());
        drop(sockets);
        // 5. 1024 tokens, EOS ignored, client gone after 0.5 s.
        let gen = json!({"prompt": "keep talking", "options": {"max_new_tokens": 1024, "ignore_eos": true}});
        let (next_s, status) = disconnect_then_next(&base, &gen, Duration::from_millis(500)).await;
        println!("| 1024 tokens, client gone after 0.5 s | next request {status} | {next_s:.2} s after the disconnect |");
        // 6. The next valid request.
        let t = Instant::now();
        let r = post(&client, &plan, &json!({"prompt": "turn left", "options": {"max_new_tokens": 8}})).await;
        println!("| a valid request afterwards | {} | {:.2} s |", r.map(|r| r.0).unwrap_or(0), t.elapsed().as_secs_f64());

        let metrics = reqwest::get(format!("{base}/metrics"))
            .await
            .expect("metrics")
            .text()
            .await
            .unwrap_or_default();
        for line in metrics.lines().filter(|l| {
            l.starts_with("echovla_cancellations_total") || l.starts_with("echovla_generated_tokens_total")
        }) {
            println!("    {line}");
        }
        done.store(true, Ordering::Relaxed);
        let polls = health.await.unwrap_or(0);
        let peak_rss = rss.stop().await;
        let worst = worst_health_us.load(Ordering::Relaxed);
        let worst = if worst == u64::MAX {
            "a poll failed".to_string()
        } else {
            format!("{:.1} ms", worst as f64 / 1e3)
        };
        println!("/health: {polls} polls, worst {worst}");
        println!(
            "RSS: start {:.2} GB, peak {:.2} GB, end {:.2} GB",
            baseline as f64 / 1e9,
            peak_rss as f64 / 1e9,
            rss_bytes() as f64 / 1e9
        );
        server.stop().await;
    });
}
