//! Shared by the `server_*` tests: a server on 127.0.0.1:0 (tiny fixture model or a scripted backend),
//! proto/openapi.yaml as validators, SSE parsing, metric reading, generated media.
#![allow(dead_code)]

use std::io::Cursor;
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use echovla::engine::{Backend, Completion, Engine, PipelineBackend, Task};
use echovla::generate::{FinishReason, Usage};
use echovla::pipeline::request::MediaInput;
use echovla::pipeline::{GenerateOutput, Pipeline, PipelineError, Timings};
use echovla::plan::PlanParser;
use echovla::prompt::conversation::Part;
use echovla::server::{Server, ServerConfig};
use serde_json::Value;

pub fn tiny_omni_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/models/tiny-omni")
}

pub fn load_tiny_omni() -> Result<PipelineBackend, String> {
    let dir = tiny_omni_dir();
    let pipeline = Pipeline::load(
        &dir.to_string_lossy(),
        &candle_core::Device::Cpu,
        &Default::default(),
    )
    .map_err(|e| e.to_string())?;
    PipelineBackend::new(pipeline).map_err(|e| e.to_string())
}

pub struct TestServer {
    pub base: String,
    pub engine: Engine,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    join: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl TestServer {
    /// A server on the tiny fixture model, ready.
    pub async fn tiny(config: ServerConfig) -> TestServer {
        let server = Self::start(config, load_tiny_omni).await;
        server.wait_ready().await;
        server
    }

    /// A server on any backend; not waited for.
    pub async fn start<B, F>(config: ServerConfig, load: F) -> TestServer
    where
        B: Backend,
        F: FnOnce() -> Result<B, String> + Send + 'static,
    {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind 127.0.0.1:0");
        let addr = listener
            .local_addr()
            .expect("a bound socket has an address");
        let server = Server::new(config, load);
        let engine = server.engine().clone();
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let join = tokio::spawn(server.serve(listener, async move {
            let _ = rx.await;
        }));
        TestServer {
            base: format!("http://{addr}"),
            engine,
            stop: Some(tx),
            join,
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub async fn wait_ready(&self) {
        let until = Instant::now() + Duration::from_secs(60);
        while Instant::now() < until {
            if let Ok(r) = reqwest::get(self.url("/ready")).await {
                if r.status() == 200 {
                    return;
                }
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        panic!("the server did not become ready");
    }

    /// Signals shutdown (as SIGTERM would) without waiting.
    pub fn signal_stop(&mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
    }

    /// Shuts down and waits for the server to finish.
    pub async fn stop(mut self) {
        self.signal_stop();
        let result = tokio::time::timeout(Duration::from_secs(60), self.join)
            .await
            .expect("the server stops within a minute");
        result
            .expect("the server task did not panic")
            .expect("serve returned Ok");
    }

    pub async fn metrics(&self) -> String {
        reqwest::get(self.url("/metrics"))
            .await
            .expect("GET /metrics")
            .text()
            .await
            .expect("metrics text")
    }
}

/// Base64 (standard alphabet) of media bytes, as the JSON requests carry them.
pub fn b64(bytes: &[u8]) -> String {
    use base64::Engine as _;
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// The value of one series line (`name{labels}`) in Prometheus text; NaN when absent.
pub fn metric(text: &str, series: &str) -> f64 {
    echovla::server::metrics::series_value(text, series).unwrap_or(f64::NAN)
}

/// Polls /metrics until `series` reaches `at_least` (work is cancelled asynchronously).
pub async fn wait_metric(server: &TestServer, series: &str, at_least: f64) -> f64 {
    let until = Instant::now() + Duration::from_secs(20);
    loop {
        let v = metric(&server.metrics().await, series);
        if v >= at_least || Instant::now() > until {
            return v;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// One SSE event: its name (`message` when unnamed) and its data lines joined.
#[derive(Debug, Clone, PartialEq)]
pub struct SseEvent {
    pub event: String,
    pub data: String,
}

pub fn parse_sse(text: &str) -> Vec<SseEvent> {
    let mut events = Vec::new();
    for block in text.split("\n\n") {
        let mut event = None;
        let mut data = Vec::new();
        for line in block.lines() {
            if let Some(v) = line.strip_prefix("event:") {
                event = Some(v.trim_start().to_string());
            } else if let Some(v) = line.strip_prefix("data:") {
                data.push(v.strip_prefix(' ').unwrap_or(v).to_string());
            }
        }
        if !data.is_empty() {
            events.push(SseEvent {
                event: event.unwrap_or_else(|| "message".into()),
                data: data.join("\n"),
            });
        }
    }
    events
}

/// proto/openapi.yaml, for validating real responses.
pub struct Spec {
    doc: Value,
}

impl Spec {
    pub fn load() -> Spec {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("proto/openapi.yaml");
        let text = std::fs::read_to_string(&path).expect("proto/openapi.yaml is readable");
        let doc: Value = serde_saphyr::from_str(&text).expect("proto/openapi.yaml is valid YAML");
        assert_eq!(doc["openapi"], "3.1.0");
        Spec { doc }
    }

    pub fn doc(&self) -> &Value {
        &self.doc
    }

    fn pointer(&self, pointer: &str) -> &Value {
        self.doc
            .pointer(pointer)
            .unwrap_or_else(|| panic!("openapi.yaml has nothing at {pointer}"))
    }

    /// The document's JSON pointer of `path`'s `method` response for `status`, `$ref`s followed.
    fn response_pointer(&self, path: &str, method: &str, status: u16) -> String {
        let escaped = path.replace('~', "~0").replace('/', "~1");
        let mut pointer = format!("/paths/{escaped}/{method}/responses/{status}");
        while let Some(r) = self.pointer(&pointer).get("$ref").and_then(Value::as_str) {
            pointer = r.trim_start_matches('#').to_string();
        }
        pointer
    }

    /// What is wrong with `instance` against the schema at a JSON pointer of the document.
    pub fn errors_at(&self, pointer: &str, instance: &Value) -> Vec<String> {
        self.pointer(pointer);
        // The document itself is the root schema (OpenAPI 3.1 schemas are JSON Schema 2020-12), so
        // that `#/components/...` references resolve; `$ref` selects the schema to apply.
        let mut root = self.doc.clone();
        root["$ref"] = Value::String(format!("#{pointer}"));
        let validator = jsonschema::draft202012::new(&root)
            .unwrap_or_else(|e| panic!("the schema at {pointer} does not compile: {e}"));
        validator
            .iter_errors(instance)
            .map(|e| format!("{} at {}", e, e.instance_path()))
            .collect()
    }

    /// Validates `instance` against the schema at a JSON pointer of the document.
    pub fn validate_at(&self, pointer: &str, instance: &Value) {
        let errors = self.errors_at(pointer, instance);
        assert!(
            errors.is_empty(),
            "response does not match {pointer}:\n{}\ninstance: {instance:#}",
            errors.join("\n")
        );
    }

    /// Validates a JSON body against the spec for this route, status and content type.
    pub fn validate_response(
        &self,
        path: &str,
        method: &str,
        status: u16,
        content_type: &str,
        body: &Value,
    ) {
        let ct = content_type.replace('/', "~1");
        let pointer = format!(
            "{}/content/{ct}/schema",
            self.response_pointer(path, method, status)
        );
        self.validate_at(&pointer, body);
    }

    /// Validates each SSE event's data against the operation's `x-sse-events`.
    pub fn validate_sse(&self, path: &str, method: &str, events: &[SseEvent]) {
        let base = self.response_pointer(path, method, 200);
        let terminator = self
            .doc
            .pointer(&format!("{base}/x-sse-terminator"))
            .and_then(Value::as_str);
        for (i, e) in events.iter().enumerate() {
            if Some(e.data.as_str()) == terminator {
                assert_eq!(i, events.len() - 1, "{:?} is the last event", terminator);
                continue;
            }
            let data: Value = serde_json::from_str(&e.data)
                .unwrap_or_else(|err| panic!("event {i} data is not JSON ({err}): {}", e.data));
            self.validate_at(&format!("{base}/x-sse-events/{}", e.event), &data);
        }
    }

    /// Validates a request body against the operation's request schema (the tests' own requests).
    pub fn validate_request(&self, path: &str, method: &str, content_type: &str, body: &Value) {
        let escaped = path.replace('/', "~1");
        let ct = content_type.replace('/', "~1");
        self.validate_at(
            &format!("/paths/{escaped}/{method}/requestBody/content/{ct}/schema"),
            body,
        );
    }
}

/// Validates a reqwest response's JSON body against the spec; returns the status and body.
pub async fn checked_json(
    spec: &Spec,
    path: &str,
    method: &str,
    response: reqwest::Response,
) -> (u16, Value) {
    let status = response.status().as_u16();
    let ct = response
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    assert!(
        ct.starts_with("application/json"),
        "{path} {status}: content-type {ct:?}"
    );
    assert!(
        response.headers().contains_key("x-request-id"),
        "every response carries x-request-id"
    );
    let body: Value = response.json().await.expect("a JSON body");
    spec.validate_response(path, method, status, "application/json", &body);
    (status, body)
}

/// A mono 16-bit WAV of `duration_s` seconds of a 220 Hz tone.
pub fn wav_bytes(duration_s: f64, sample_rate_hz: u32) -> Vec<u8> {
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate: sample_rate_hz,
        bits_per_sample: 16,
        sample_format: hound::SampleFormat::Int,
    };
    let mut out = Cursor::new(Vec::new());
    {
        let mut w = hound::WavWriter::new(&mut out, spec).expect("in-memory WAV writer");
        let n = (duration_s * sample_rate_hz as f64) as usize;
        for i in 0..n {
            let t = i as f64 / sample_rate_hz as f64;
            let s = (0.3 * (2.0 * std::f64::consts::PI * 220.0 * t).sin() * i16::MAX as f64) as i16;
            w.write_sample(s).expect("in-memory write");
        }
        w.finalize().expect("in-memory finalize");
    }
    out.into_inner()
}

/// A JPEG of a gradient.
pub fn jpeg_bytes(width: u32, height: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, 128])
    });
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg)
        .expect("in-memory JPEG");
    out.into_inner()
}

/// A scripted backend: `tokens` deltas `delay` apart, or a description of what it received when the
/// prompt is "describe"; "panic" panics.
pub struct Scripted {
    pub tokens: usize,
    pub delay: Duration,
}

/// A loader for [`TestServer::start`]: a [`Scripted`] backend of `tokens` tokens, `delay` apart.
pub fn scripted(tokens: usize, delay: Duration) -> impl FnOnce() -> Result<Scripted, String> {
    move || Ok(Scripted { tokens, delay })
}

impl Backend for Scripted {
    fn model_name(&self) -> String {
        "scripted".into()
    }

    fn run(
        &mut self,
        task: &Task,
        on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
    ) -> Result<Completion, PipelineError> {
        let (summary, prompt) = describe(task);
        if prompt.as_deref() == Some("panic") {
            panic!("scripted panic inside a request");
        }
        let deltas: Vec<String> = if prompt.as_deref() == Some("describe") {
            vec![summary]
        } else {
            (0..self.tokens).map(|i| format!("t{i} ")).collect()
        };
        let mut text = String::new();
        let mut finish_reason = FinishReason::Length;
        for d in &deltas {
            std::thread::sleep(self.delay);
            text.push_str(d);
            if on_text(d).is_break() {
                finish_reason = FinishReason::Cancelled;
                break;
            }
        }
        Ok(Completion {
            generation: GenerateOutput {
                text: text.clone(),
                finish_reason,
                usage: Usage::new(1, text.split_whitespace().count()),
                timings: Timings::default(),
                generated_ids: vec![],
            },
            plan: PlanParser::default().parse(&text),
        })
    }
}

/// What a task carried, as one line of text; and its user prompt.
fn describe(task: &Task) -> (String, Option<String>) {
    match task {
        Task::Plan(req) => {
            let audio = match &req.audio {
                Some(echovla::pipeline::request::AudioInput::Samples(clip)) => {
                    format!("audio {:.2}s@{}", clip.duration_s(), clip.sample_rate_hz)
                }
                Some(_) => "audio encoded".into(),
                None => "no audio".into(),
            };
            let summary = format!(
                "image {} frames {} fps {:?} {audio} system {:?} max_new_tokens {} temperature {}",
                req.image.as_ref().map_or(0, |m| m.bytes.len()),
                req.frames.len(),
                req.fps,
                req.system,
                req.options.generate.max_new_tokens,
                req.options.generate.sampling.temperature,
            );
            (summary, req.prompt.clone())
        }
        Task::Chat {
            conversation,
            options,
            ..
        } => {
            let mut parts = Vec::new();
            let mut last_text = None;
            for m in conversation {
                for p in &m.parts {
                    parts.push(match p {
                        Part::Text(t) => {
                            last_text = Some(t.clone());
                            format!("{}:text", m.role)
                        }
                        Part::Image(MediaInput::Image(img)) => {
                            format!("{}:image{}", m.role, img.bytes.len())
                        }
                        Part::Audio(MediaInput::Audio(
                            echovla::pipeline::request::AudioInput::Samples(c),
                        )) => {
                            format!("{}:audio{:.2}s", m.role, c.duration_s())
                        }
                        _ => format!("{}:other", m.role),
                    });
                }
            }
            let summary = format!(
                "{} max_new_tokens {}",
                parts.join(","),
                options.generate.max_new_tokens
            );
            (summary, last_text)
        }
        Task::Prepared(req) => (format!("prepared {} tokens", req.prompt_tokens()), None),
        Task::Session(job) => (format!("session step {}", job.step.name()), None),
    }
}
