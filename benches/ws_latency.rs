//! Latency of a streamed driving command against the one-shot request, on a mid-size random-weight
//! model served by a real server: speech streamed in real time over `/v1/stream` (time from
//! `command_end` to the first `token` event) vs the same image, audio and options posted to
//! `/v1/plan?stream=true` (time from sending the request to the first SSE `token` event).
//!
//! A custom harness (each streamed run takes the speech's own duration): `cargo bench --bench
//! ws_latency [-- REPS]`. Results are recorded in `benches/RESULTS.md`.

use std::io::Cursor;
use std::time::{Duration, Instant};

use echovla::pipeline::session::ClampPolicy;
use echovla::server::ws::WsLimits;
use echovla::server::ServerConfig;
use futures::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::Message;

#[path = "support/mid.rs"]
mod mid;
use mid::{median, root, MidServer};

/// A 448×252 camera frame (16:9; 144 image tokens).
fn camera_jpeg() -> Vec<u8> {
    let img = image::RgbImage::from_fn(448, 252, |x, y| {
        image::Rgb([
            (x * 7 % 256) as u8,
            (y * 5 % 256) as u8,
            ((x + y) % 256) as u8,
        ])
    });
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg)
        .expect("in-memory JPEG");
    out.into_inner()
}

/// The first `seconds` of a 16-bit mono fixture WAV, as a WAV.
fn speech(rel: &str, seconds: f64) -> (Vec<u8>, f64) {
    let bytes = std::fs::read(root().join("tests/fixtures").join(rel)).expect("fixture speech");
    let reader = hound::WavReader::new(Cursor::new(bytes)).expect("a WAV");
    let spec = reader.spec();
    let n = (seconds * spec.sample_rate as f64) as usize;
    let samples: Vec<i16> = reader
        .into_samples::<i16>()
        .take(n)
        .map(|s| s.expect("a sample"))
        .collect();
    let mut out = Cursor::new(Vec::new());
    {
        let mut w = hound::WavWriter::new(&mut out, spec).expect("writer");
        for s in &samples {
            w.write_sample(*s).expect("write");
        }
        w.finalize().expect("finalize");
    }
    (
        out.into_inner(),
        samples.len() as f64 / spec.sample_rate as f64,
    )
}

const OPTIONS: &str = r#"{"max_new_tokens": 4, "ignore_eos": true}"#;

/// `/v1/plan?stream=true`: ms from sending the request to the first token event; the server's
/// own `timings.ttft_ms`.
async fn one_shot(base: &str, image: &[u8], wav: &[u8]) -> (f64, f64) {
    use reqwest::multipart::{Form, Part};
    let form = Form::new()
        .part("image", Part::bytes(image.to_vec()).file_name("cam.jpg"))
        .part("audio", Part::bytes(wav.to_vec()).file_name("cmd.wav"))
        .text("options", OPTIONS);
    let start = Instant::now();
    let mut response = reqwest::Client::new()
        .post(format!("{base}/v1/plan?stream=true"))
        .multipart(form)
        .send()
        .await
        .expect("POST /v1/plan");
    let mut body = String::new();
    let mut first = None;
    while let Some(chunk) = response.chunk().await.expect("SSE body") {
        body.push_str(&String::from_utf8_lossy(&chunk));
        if first.is_none() && body.contains("event: token") {
            first = Some(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    let plan = body
        .split("\n\n")
        .find(|b| b.contains("event: plan"))
        .and_then(|b| b.lines().find_map(|l| l.strip_prefix("data: ")))
        .and_then(|d| serde_json::from_str::<Value>(d).ok())
        .expect("a plan event");
    (
        first.expect("a token event"),
        plan["timings"]["ttft_ms"].as_f64().unwrap_or(f64::NAN),
    )
}

struct Streamed {
    to_first_token_ms: f64,
    server_ttft_ms: f64,
    session: Value,
}

/// A session: the frame, a pause (the camera runs before the user speaks), the speech in 100 ms
/// messages at real-time pace, `command_end`; ms from sending `command_end` to the first token.
async fn streamed(base: &str, image: &[u8], wav: &[u8], id: &str) -> Streamed {
    let url = format!("{}/v1/stream", base.replacen("http://", "ws://", 1));
    let (mut ws, _) = tokio_tungstenite::connect_async(&url)
        .await
        .expect("handshake");
    let send = |v: Value| Message::Text(v.to_string().into());
    ws.send(send(json!({"type": "frame", "timestamp": 0.0})))
        .await
        .expect("send");
    ws.send(Message::Binary(image.to_vec().into()))
        .await
        .expect("send");
    tokio::time::sleep(Duration::from_secs(3)).await;
    let options: Value = serde_json::from_str(OPTIONS).expect("options");
    ws.send(send(
        json!({"type": "command_start", "id": id, "audio_format": "wav", "options": options}),
    ))
    .await
    .expect("send");
    // 100 ms of 16 kHz 16-bit audio per message; the 44-byte header rides with the first.
    let piece = 3200;
    let t0 = Instant::now();
    for (i, chunk) in wav.chunks(piece).enumerate() {
        ws.send(Message::Binary(chunk.to_vec().into()))
            .await
            .expect("send");
        tokio::time::sleep_until((t0 + Duration::from_millis(100 * (i as u64 + 1))).into()).await;
    }
    ws.send(send(json!({"type": "command_end", "id": id})))
        .await
        .expect("send");
    let end = Instant::now();
    let mut first = None;
    loop {
        let Some(Ok(Message::Text(text))) = ws.next().await else {
            continue;
        };
        let e: Value = serde_json::from_str(text.as_str()).expect("JSON event");
        match e["type"].as_str() {
            Some("token") if first.is_none() => first = Some(end.elapsed().as_secs_f64() * 1e3),
            Some("plan") => {
                let _ = ws.close(None).await;
                return Streamed {
                    to_first_token_ms: first.expect("a token before the plan"),
                    server_ttft_ms: e["timings"]["ttft_ms"].as_f64().unwrap_or(f64::NAN),
                    session: e["session"].clone(),
                };
            }
            Some("error") => panic!("{e}"),
            _ => {}
        }
    }
}

fn range(v: &[f64]) -> String {
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    format!("[{lo:.0}, {hi:.0}]")
}

async fn serve(policy: ClampPolicy) -> MidServer {
    MidServer::start(ServerConfig {
        ws: WsLimits {
            clamp_policy: policy,
            ..WsLimits::default()
        },
        ..ServerConfig::default()
    })
    .await
}

fn main() {
    let reps: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(3)
        .max(1);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    runtime.block_on(async move {
        let image = camera_jpeg();
        // The 60 s clip: its log-mel maximum rises late, so under the exact policy its early chunks
        // go stale (the worst case for streaming); one run, it takes a minute.
        let clips = [
            ("5.3 s command", speech("cases/audio_mid/audio.wav", 10.0), reps),
            ("15 s command", speech("cases/audio_long/audio.wav", 15.0), reps),
            ("60 s monologue", speech("cases/audio_long/audio.wav", 60.0), 1),
        ];
        for policy in [ClampPolicy::Exact, ClampPolicy::Running] {
            let server = serve(policy).await;
            let base = server.base.clone();
            for (name, (wav, duration_s), reps) in &clips {
                // Warm-up: first-use allocations and the tokenizer's caches.
                one_shot(&base, &image, wav).await;
                let (mut shot, mut shot_server, mut live, mut live_server) = (vec![], vec![], vec![], vec![]);
                let mut stats = Value::Null;
                for r in 0..*reps {
                    let (client_ms, server_ms) = one_shot(&base, &image, wav).await;
                    shot.push(client_ms);
                    shot_server.push(server_ms);
                    let s = streamed(&base, &image, wav, &format!("c{r}")).await;
                    live.push(s.to_first_token_ms);
                    live_server.push(s.server_ttft_ms);
                    stats = s.session;
                }
                let ratio = median(live.clone()) / median(shot.clone());
                println!(
                    "{policy:?} | {name} ({duration_s:.1} s) | one-shot TTFT {:.0} ms {} (server {:.0}) | \
                     streamed command_end→first token {:.0} ms {} (server {:.0}) | ratio {ratio:.3} | {stats}",
                    median(shot.clone()),
                    range(&shot),
                    median(shot_server),
                    median(live.clone()),
                    range(&live),
                    median(live_server),
                );
            }
            server.stop().await;
        }
    });
}
