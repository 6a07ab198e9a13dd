//! Load generator for a running `echovla serve`: N requests at concurrency C against /v1/plan or
//! /v1/chat/completions, reporting throughput and latency / time-to-first-token percentiles.
//!
//! `cargo run --release --bin loadgen -- --url http://127.0.0.1:8080 --requests 50 --concurrency 4 --stream`

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use base64::Engine as _;
use clap::{Parser, ValueEnum};
use futures::StreamExt;
use serde_json::{json, Value};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Route {
    Plan,
    Chat,
}

#[derive(Debug, Parser)]
#[command(about = "Latency and throughput of a running echovla server")]
struct Args {
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    url: String,
    #[arg(long, value_enum, default_value_t = Route::Plan)]
    route: Route,
    #[arg(long, default_value_t = 20)]
    requests: usize,
    #[arg(long, default_value_t = 2)]
    concurrency: usize,
    /// Stream responses (SSE) and measure time to the first token.
    #[arg(long)]
    stream: bool,
    #[arg(long, default_value_t = 32)]
    max_new_tokens: usize,
    /// Generate exactly --max-new-tokens tokens per request.
    #[arg(long)]
    ignore_eos: bool,
    #[arg(long, default_value = "Turn left at the next intersection, and hurry.")]
    prompt: String,
    /// Camera image sent with every request.
    #[arg(long)]
    image: Option<PathBuf>,
    /// WAV command sent with every request.
    #[arg(long)]
    audio: Option<PathBuf>,
    #[arg(long, default_value_t = 600.0)]
    timeout_s: f64,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

/// One request's outcome.
struct Sample {
    status: u16,
    latency: Duration,
    ttft: Option<Duration>,
    completion_tokens: u64,
    /// Streaming: the time between successive tokens, in ms (a chunk of k tokens after a gap g
    /// counts as k gaps of g / k).
    token_gaps_ms: Vec<f64>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    anyhow::ensure!(
        args.requests > 0 && args.concurrency > 0,
        "--requests and --concurrency must be > 0"
    );
    let body = request_body(&args)?;
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    let (samples, wall) = runtime.block_on(run(&args, &body))?;
    let summary = summarise(&args, &samples, wall);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_summary(&summary);
    }
    Ok(())
}

fn request_body(args: &Args) -> anyhow::Result<Value> {
    let b64 = |p: &PathBuf| -> anyhow::Result<String> {
        let bytes = std::fs::read(p).with_context(|| format!("cannot read {}", p.display()))?;
        Ok(base64::engine::general_purpose::STANDARD.encode(bytes))
    };
    let image = args.image.as_ref().map(b64).transpose()?;
    let audio = args.audio.as_ref().map(b64).transpose()?;
    Ok(match args.route {
        Route::Plan => {
            let mut body = json!({
                "prompt": args.prompt,
                "options": {"max_new_tokens": args.max_new_tokens, "ignore_eos": args.ignore_eos},
            });
            if let Some(image) = image {
                body["image"] = json!(image);
            }
            if let Some(audio) = audio {
                body["audio"] = json!(audio);
            }
            body
        }
        Route::Chat => {
            let mut content = Vec::new();
            if let Some(image) = image {
                content.push(json!({"type": "image_url", "image_url": {"url": format!("data:image/jpeg;base64,{image}")}}));
            }
            if let Some(audio) = audio {
                content.push(
                    json!({"type": "input_audio", "input_audio": {"data": audio, "format": "wav"}}),
                );
            }
            content.push(json!({"type": "text", "text": args.prompt}));
            json!({
                "messages": [{"role": "user", "content": content}],
                "max_tokens": args.max_new_tokens,
                "ignore_eos": args.ignore_eos,
                "stream": args.stream,
                "stream_options": if args.stream { json!({"include_usage": true}) } else { Value::Null },
            })
        }
    })
}

async fn run(args: &Args, body: &Value) -> anyhow::Result<(Vec<Sample>, Duration)> {
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs_f64(args.timeout_s))
        .build()?;
    let base = args.url.trim_end_matches('/');
    let url = match (args.route, args.stream) {
        (Route::Plan, true) => format!("{base}/v1/plan?stream=true"),
        (Route::Plan, false) => format!("{base}/v1/plan"),
        (Route::Chat, _) => format!("{base}/v1/chat/completions"),
    };
    let started = Instant::now();
    let samples = futures::stream::iter(0..args.requests)
        .map(|_| one(&client, &url, body, args.route, args.stream))
        .buffer_unordered(args.concurrency)
        .collect::<Vec<_>>()
        .await;
    Ok((samples, started.elapsed()))
}

async fn one(
    client: &reqwest::Client,
    url: &str,
    body: &Value,
    route: Route,
    stream: bool,
) -> Sample {
    let started = Instant::now();
    let failed = |status| Sample {
        status,
        latency: started.elapsed(),
        ttft: None,
        completion_tokens: 0,
        token_gaps_ms: Vec::new(),
    };
    let mut response = match client.post(url).json(body).send().await {
        Ok(r) => r,
        Err(_) => return failed(0),
    };
    let status = response.status().as_u16();
    if status != 200 {
        return failed(status);
    }
    let mut text = String::new();
    let mut ttft = None;
    let mut token_gaps_ms = Vec::new();
    let (mut seen, mut last_token_at) = (0usize, None::<Instant>);
    let first_token_marker = match route {
        Route::Plan => "event: token",
        Route::Chat => "\"delta\":{\"content\"",
    };
    loop {
        match response.chunk().await {
            Ok(Some(chunk)) => {
                text.push_str(&String::from_utf8_lossy(&chunk));
                if stream && ttft.is_none() && text.contains(first_token_marker) {
                    ttft = Some(started.elapsed());
                }
                if stream {
                    let now = Instant::now();
                    let count = text.matches(first_token_marker).count();
                    let new = count - seen;
                    if new > 0 {
                        if let Some(last) = last_token_at {
                            let gap = (now - last).as_secs_f64() * 1e3 / new as f64;
                            token_gaps_ms.extend(std::iter::repeat_n(gap, new));
                        }
                        last_token_at = Some(now);
                        seen = count;
                    }
                }
            }
            Ok(None) => break,
            Err(_) => return failed(0),
        }
    }
    Sample {
        status,
        latency: started.elapsed(),
        ttft,
        completion_tokens: completion_tokens(&text),
        token_gaps_ms,
    }
}

/// `usage.completion_tokens` of the last JSON object in the body (whole response or SSE data).
fn completion_tokens(text: &str) -> u64 {
    let candidates = text
        .lines()
        .filter_map(|l| l.strip_prefix("data: "))
        .chain(std::iter::once(text));
    candidates
        .filter_map(|d| serde_json::from_str::<Value>(d).ok())
        .filter_map(|v| v["usage"]["completion_tokens"].as_u64())
        .next_back()
        .unwrap_or(0)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[rank.min(sorted.len() - 1)]
}

fn distribution(mut values: Vec<f64>) -> Value {
    values.sort_by(f64::total_cmp);
    json!({
        "p50": percentile(&values, 50.0),
        "p90": percentile(&values, 90.0),
        "p99": percentile(&values, 99.0),
        "max": values.last().copied().unwrap_or(f64::NAN),
    })
}

fn summarise(args: &Args, samples: &[Sample], wall: Duration) -> Value {
    let ok: Vec<&Sample> = samples.iter().filter(|s| s.status == 200).collect();
    let mut statuses = std::collections::BTreeMap::new();
    for s in samples {
        *statuses.entry(s.status.to_string()).or_insert(0u64) += 1;
    }
    let tokens: u64 = ok.iter().map(|s| s.completion_tokens).sum();
    let wall_s = wall.as_secs_f64();
    json!({
        "url": args.url,
        "route": format!("{:?}", args.route).to_lowercase(),
        "stream": args.stream,
        "requests": samples.len(),
        "concurrency": args.concurrency,
        "statuses": statuses,
        "wall_s": wall_s,
        "requests_per_s": ok.len() as f64 / wall_s,
        "completion_tokens": tokens,
        "tokens_per_s": tokens as f64 / wall_s,
        "latency_ms": distribution(ok.iter().map(|s| s.latency.as_secs_f64() * 1e3).collect()),
        "ttft_ms": distribution(ok.iter().filter_map(|s| s.ttft).map(|t| t.as_secs_f64() * 1e3).collect()),
        "inter_token_ms": distribution(ok.iter().flat_map(|s| s.token_gaps_ms.iter().copied()).collect()),
    })
}

fn print_summary(s: &Value) {
    println!(
        "{} requests to {} ({}, concurrency {}) in {:.2} s; statuses {}",
        s["requests"],
        s["route"],
        if s["stream"] == true {
            "streamed"
        } else {
            "whole"
        },
        s["concurrency"],
        s["wall_s"].as_f64().unwrap_or(0.0),
        s["statuses"]
    );
    println!(
        "throughput: {:.2} req/s, {:.1} generated tokens/s ({} tokens)",
        s["requests_per_s"].as_f64().unwrap_or(0.0),
        s["tokens_per_s"].as_f64().unwrap_or(0.0),
        s["completion_tokens"]
    );
    for key in ["latency_ms", "ttft_ms", "inter_token_ms"] {
        let d = &s[key];
        println!(
            "{key}: p50 {:.1}  p90 {:.1}  p99 {:.1}  max {:.1}",
            d["p50"].as_f64().unwrap_or(f64::NAN),
            d["p90"].as_f64().unwrap_or(f64::NAN),
            d["p99"].as_f64().unwrap_or(f64::NAN),
            d["max"].as_f64().unwrap_or(f64::NAN)
        );
    }
}
