//! The HTTP API over a real socket, every response validated against proto/openapi.yaml: /v1/plan as
//! multipart, JSON and SSE; OpenAI chat as JSON and SSE; models, health, ready, metrics.

mod server_support;

use std::time::Duration;

use base64::Engine as _;
use echovla::server::ServerConfig;
use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};
use server_support::{
    checked_json, jpeg_bytes, metric, parse_sse, wav_bytes, Scripted, Spec, TestServer,
};

const B64: base64::engine::GeneralPurpose = base64::engine::general_purpose::STANDARD;

fn client() -> reqwest::Client {
    reqwest::Client::new()
}

async fn scripted() -> TestServer {
    let server = TestServer::start(ServerConfig::default(), || {
        Ok(Scripted {
            tokens: 3,
            delay: Duration::ZERO,
        })
    })
    .await;
    server.wait_ready().await;
    server
}

#[tokio::test]
async fn plan_multipart_json_and_stream_on_the_tiny_model() {
    let spec = Spec::load();
    let server = TestServer::tiny(ServerConfig::default()).await;
    let form = Form::new()
        .text("prompt", "Turn left at the next intersection.")
        .text("options", r#"{"max_new_tokens": 6, "ignore_eos": true}"#);
    let r = client()
        .post(server.url("/v1/plan"))
        .multipart(form)
        .send()
        .await
        .expect("POST");
    let (status, multipart) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 200, "{multipart}");
    assert_eq!(multipart["model"], "tiny-omni");
    assert_eq!(multipart["usage"]["completion_tokens"], 6);
    assert_eq!(multipart["finish_reason"], "length");
    assert_eq!(
        multipart["plan"]["reasoning"].as_str().map(str::trim),
        multipart["text"].as_str().map(str::trim)
    );

    // The same request as JSON gives the same greedy text.
    let body = json!({"prompt": "Turn left at the next intersection.", "options": {"max_new_tokens": 6, "ignore_eos": true}});
    spec.validate_request("/v1/plan", "post", "application/json", &body);
    let r = client()
        .post(server.url("/v1/plan"))
        .json(&body)
        .send()
        .await
        .expect("POST");
    let (status, as_json) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 200, "{as_json}");
    assert_eq!(as_json["text"], multipart["text"]);

    // Streaming: token events concatenate to the final plan event's text.
    let r = client()
        .post(server.url("/v1/plan?stream=true"))
        .json(&body)
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), 200);
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap_or("")
        .starts_with("text/event-stream"));
    let events = parse_sse(&r.text().await.expect("stream body"));
    spec.validate_sse("/v1/plan", "post", &events);
    let (last, tokens) = events.split_last().expect("at least the plan event");
    assert_eq!(last.event, "plan");
    assert!(tokens.iter().all(|e| e.event == "token"));
    let streamed: String = tokens
        .iter()
        .map(|e| {
            serde_json::from_str::<Value>(&e.data).expect("JSON")["text"]
                .as_str()
                .unwrap_or("")
                .to_string()
        })
        .collect();
    let final_event: Value = serde_json::from_str(&last.data).expect("JSON");
    assert_eq!(final_event["text"], as_json["text"]);
    assert_eq!(streamed, as_json["text"].as_str().unwrap_or(""));
    server.stop().await;
}

#[tokio::test]
async fn chat_completions_json_and_stream_on_the_tiny_model() {
    let spec = Spec::load();
    let server = TestServer::tiny(ServerConfig::default()).await;
    let body = json!({
        "model": "tiny-omni",
        "messages": [
            {"role": "system", "content": "You are a driving assistant."},
            {"role": "user", "content": [{"type": "text", "text": "Where should I go?"}]}
        ],
        "max_tokens": 5,
        "ignore_eos": true
    });
    spec.validate_request("/v1/chat/completions", "post", "application/json", &body);
    let r = client()
        .post(server.url("/v1/chat/completions"))
        .json(&body)
        .send()
        .await
        .expect("POST");
    let (status, whole) = checked_json(&spec, "/v1/chat/completions", "post", r).await;
    assert_eq!(status, 200, "{whole}");
    assert_eq!(whole["object"], "chat.completion");
    assert_eq!(whole["usage"]["completion_tokens"], 5);
    assert_eq!(whole["choices"][0]["finish_reason"], "length");
    let content = whole["choices"][0]["message"]["content"]
        .as_str()
        .unwrap_or("")
        .to_string();

    let mut stream_body = body.clone();
    stream_body["stream"] = json!(true);
    stream_body["stream_options"] = json!({"include_usage": true});
    let r = client()
        .post(server.url("/v1/chat/completions"))
        .json(&stream_body)
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), 200);
    let events = parse_sse(&r.text().await.expect("stream body"));
    spec.validate_sse("/v1/chat/completions", "post", &events);
    assert_eq!(events.last().map(|e| e.data.as_str()), Some("[DONE]"));
    let chunks: Vec<Value> = events[..events.len() - 1]
        .iter()
        .map(|e| serde_json::from_str(&e.data).expect("JSON chunk"))
        .collect();
    assert_eq!(chunks[0]["choices"][0]["delta"]["role"], "assistant");
    let streamed: String = chunks
        .iter()
        .filter_map(|c| {
            c["choices"].get(0)?["delta"]["content"]
                .as_str()
                .map(str::to_string)
        })
        .collect();
    assert_eq!(
        streamed, content,
        "streamed deltas equal the non-streamed content"
    );
    let finish = chunks
        .iter()
        .find(|c| c["choices"][0]["finish_reason"].is_string())
        .expect("a finish chunk");
    assert_eq!(finish["choices"][0]["finish_reason"], "length");
    assert!(
        finish["plan"].is_object(),
        "the plan rides along on the last choice chunk"
    );
    let usage = chunks.last().expect("a usage chunk");
    assert_eq!(usage["choices"], json!([]));
    assert_eq!(usage["usage"], whole["usage"]);
    server.stop().await;
}

#[tokio::test]
async fn models_health_ready_and_metrics() {
    let spec = Spec::load();
    let server = TestServer::tiny(ServerConfig::default()).await;
    for path in ["/v1/models", "/health", "/ready"] {
        let r = client().get(server.url(path)).send().await.expect("GET");
        let (status, body) = checked_json(&spec, path, "get", r).await;
        assert_eq!(status, 200, "{path}: {body}");
    }
    let r = client()
        .get(server.url("/v1/models"))
        .send()
        .await
        .expect("GET");
    let (_, models) = checked_json(&spec, "/v1/models", "get", r).await;
    assert_eq!(models["data"][0]["id"], "tiny-omni");
    // A request id sent by the client comes back.
    let r = client()
        .get(server.url("/health"))
        .header("x-request-id", "abc-123")
        .send()
        .await
        .expect("GET");
    assert_eq!(r.headers()["x-request-id"], "abc-123");
    let r = client()
        .get(server.url("/metrics"))
        .send()
        .await
        .expect("GET");
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap_or("")
        .starts_with("text/plain"));
    let text = r.text().await.expect("metrics text");
    assert_eq!(
        metric(
            &text,
            r#"echovla_http_requests_total{route="/health",status="200",code=""}"#
        ),
        2.0
    );
    for series in [
        "echovla_queue_depth",
        "echovla_in_flight",
        "echovla_generated_tokens_total",
        r#"echovla_cancellations_total{reason="client_gone"}"#,
    ] {
        assert!(
            metric(&text, series).is_finite(),
            "{series} missing from:\n{text}"
        );
    }
    assert!(
        text.contains("echovla_http_request_duration_seconds_bucket"),
        "latency histogram"
    );
    server.stop().await;
}

#[tokio::test]
async fn multipart_and_json_media_reach_the_engine_decoded() {
    let spec = Spec::load();
    let server = scripted().await;
    let jpeg = jpeg_bytes(64, 48);
    let wav = wav_bytes(1.5, 16_000);
    let form = Form::new()
        .part("image", Part::bytes(jpeg.clone()).file_name("cam.jpg"))
        .part("audio", Part::bytes(wav.clone()).file_name("cmd.wav"))
        .text("prompt", "describe")
        .text("system", "be brief")
        .text("options", r#"{"max_new_tokens": 7, "temperature": 0.5}"#);
    let r = client()
        .post(server.url("/v1/plan"))
        .multipart(form)
        .send()
        .await
        .expect("POST");
    let (status, body) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 200, "{body}");
    let expected = format!(
        "image {} frames 0 fps None audio 1.50s@16000 system Some(\"be brief\") max_new_tokens 7 temperature 0.5",
        jpeg.len()
    );
    assert_eq!(body["text"], expected);
    assert_eq!(body["model"], "scripted");

    // Frames as JSON with base64 and a data: URL.
    let frames = vec![
        B64.encode(&jpeg),
        format!("data:image/jpeg;base64,{}", B64.encode(&jpeg)),
    ];
    let req = json!({"frames": frames, "audio": B64.encode(&wav), "prompt": "describe", "options": {"fps": 2.0}});
    spec.validate_request("/v1/plan", "post", "application/json", &req);
    let r = client()
        .post(server.url("/v1/plan"))
        .json(&req)
        .send()
        .await
        .expect("POST");
    let (status, body) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 200, "{body}");
    assert!(
        body["text"]
            .as_str()
            .unwrap_or("")
            .starts_with("image 0 frames 2 fps Some(2.0) audio 1.50s@16000"),
        "{body}"
    );

    // OpenAI content parts: image_url data URL and input_audio.
    let chat = json!({
        "messages": [{"role": "user", "content": [
            {"type": "image_url", "image_url": {"url": format!("data:image/jpeg;base64,{}", B64.encode(&jpeg))}},
            {"type": "input_audio", "input_audio": {"data": B64.encode(&wav), "format": "wav"}},
            {"type": "text", "text": "describe"}
        ]}],
        "max_completion_tokens": 9
    });
    spec.validate_request("/v1/chat/completions", "post", "application/json", &chat);
    let r = client()
        .post(server.url("/v1/chat/completions"))
        .json(&chat)
        .send()
        .await
        .expect("POST");
    let (status, body) = checked_json(&spec, "/v1/chat/completions", "post", r).await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(
        body["choices"][0]["message"]["content"],
        format!(
            "user:image{},user:audio1.50s,user:text max_new_tokens 9",
            jpeg.len()
        )
    );
    server.stop().await;
}

#[tokio::test]
async fn camera_and_voice_on_the_tiny_model() {
    let spec = Spec::load();
    let server = TestServer::tiny(ServerConfig::default()).await;
    let jpeg = jpeg_bytes(112, 84);
    let wav = wav_bytes(1.2, 16_000);
    let text_only = {
        let form = Form::new()
            .text("prompt", "go")
            .text("options", r#"{"max_new_tokens": 3}"#);
        let r = client()
            .post(server.url("/v1/plan"))
            .multipart(form)
            .send()
            .await
            .expect("POST");
        let (status, body) = checked_json(&spec, "/v1/plan", "post", r).await;
        assert_eq!(status, 200, "{body}");
        body["usage"]["prompt_tokens"].as_u64().unwrap_or(0)
    };
    let form = Form::new()
        .part("image", Part::bytes(jpeg.clone()).file_name("cam.jpg"))
        .part("audio", Part::bytes(wav.clone()).file_name("cmd.wav"))
        .text("prompt", "go")
        .text("options", r#"{"max_new_tokens": 3}"#);
    let r = client()
        .post(server.url("/v1/plan"))
        .multipart(form)
        .send()
        .await
        .expect("POST");
    let (status, body) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 200, "{body}");
    let with_media = body["usage"]["prompt_tokens"].as_u64().unwrap_or(0);
    let arousal = &body["plan"]["acoustic_arousal"]["arousal"];
    assert!(
        arousal.is_number(),
        "the plan carries the command's acoustic arousal: {body}"
    );
    assert!(
        with_media > text_only + 10,
        "image and audio placeholders: {with_media} vs {text_only}"
    );
    assert!(
        body["timings"]["vision_encoder_ms"].as_f64().unwrap_or(0.0) > 0.0,
        "{body}"
    );
    assert!(
        body["timings"]["audio_encoder_ms"].as_f64().unwrap_or(0.0) > 0.0,
        "{body}"
    );

    // Frames as a video (with a command: frames alone are not a plan request).
    let form = Form::new()
        .part("frame", Part::bytes(jpeg.clone()))
        .part("frame", Part::bytes(jpeg.clone()))
        .text("prompt", "go")
        .text("options", r#"{"max_new_tokens": 2, "fps": 2.0}"#);
    let r = client()
        .post(server.url("/v1/plan"))
        .multipart(form)
        .send()
        .await
        .expect("POST");
    let (status, body) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 200, "{body}");

    // The same media through the OpenAI route, with the driving system prompt /v1/plan uses.
    let chat = json!({
        "messages": [
          {"role": "system", "content": echovla::pipeline::DRIVING_SYSTEM_PROMPT.trim_end()},
          {"role": "user", "content": [
            {"type": "image_url", "image_url": {"url": format!("data:image/jpeg;base64,{}", B64.encode(&jpeg))}},
            {"type": "input_audio", "input_audio": {"data": B64.encode(&wav), "format": "wav"}},
            {"type": "text", "text": "go"}
        ]}],
        "max_tokens": 3
    });
    let r = client()
        .post(server.url("/v1/chat/completions"))
        .json(&chat)
        .send()
        .await
        .expect("POST");
    let (status, body) = checked_json(&spec, "/v1/chat/completions", "post", r).await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(
        body["usage"]["prompt_tokens"].as_u64(),
        Some(with_media),
        "same prompt as /v1/plan"
    );
    server.stop().await;
}

#[tokio::test]
async fn constrained_decoding_yields_a_parsed_plan() {
    let spec = Spec::load();
    let server = TestServer::tiny(ServerConfig::default()).await;
    let body =
        json!({"prompt": "Turn left.", "options": {"constrain_cot": true, "max_new_tokens": 400}});
    let r = client()
        .post(server.url("/v1/plan"))
        .json(&body)
        .send()
        .await
        .expect("POST");
    let (status, plan) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 200, "{plan}");
    let waypoints = plan["plan"]["waypoints"].as_array().expect("waypoints");
    assert_eq!(waypoints.len(), 6, "{plan}");
    assert_eq!(waypoints[5]["t"], 3.0);
    assert!(plan["plan"].get("error").is_none(), "{plan}");
    assert!(plan["plan"]["emotion"].is_string(), "{plan}");

    let chat = json!({
        "messages": [{"role": "user", "content": "Turn left."}],
        "max_tokens": 400,
        "constrain_cot": true,
        "stream": true
    });
    let r = client()
        .post(server.url("/v1/chat/completions"))
        .json(&chat)
        .send()
        .await
        .expect("POST");
    let events = parse_sse(&r.text().await.expect("stream"));
    spec.validate_sse("/v1/chat/completions", "post", &events);
    let last_chunk: Value = events
        .iter()
        .rev()
        .find_map(|e| serde_json::from_str::<Value>(&e.data).ok())
        .expect("a JSON chunk");
    let waypoints = last_chunk["plan"]["waypoints"]
        .as_array()
        .expect("waypoints on the last chunk");
    assert_eq!(waypoints.len(), 6, "{last_chunk}");
    server.stop().await;
}
