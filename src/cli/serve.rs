//! `echovla serve`: the HTTP server on a checkpoint (or the built-in demo model).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use clap::Args;

use super::common::ModelArgs;
use crate::engine::{Engine, EngineConfig, EngineState, PipelineBackend};
use crate::pipeline::prefix_cache::PrefixCache;
use crate::pipeline::Pipeline;
use crate::plan::Frame;
use crate::server::{shutdown, ApiKey, Limits, Server, ServerConfig};

#[derive(Debug, Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    #[arg(long, default_value_t = 8080)]
    pub port: u16,
    /// Model id in responses and /v1/models (default: the checkpoint directory's name).
    #[arg(long)]
    pub served_model_name: Option<String>,
    /// Coordinate frame the model writes trajectories in (x_forward_y_left or x_right_y_forward).
    #[arg(long, default_value = "x_forward_y_left")]
    pub trajectory_frame: Frame,
    /// Requests that may wait for the model; more get 429.
    #[arg(long, default_value_t = 16)]
    pub queue_capacity: usize,
    /// Sequences decoded together in one batched step (continuous batching); 1 serves one request
    /// at a time.
    #[arg(long, default_value_t = 8)]
    pub max_batch_size: usize,
    /// KV-cache memory (MiB) the running sequences may reserve together, each its prompt plus its
    /// max_new_tokens; a request that does not fit waits. Default: no cap.
    #[arg(long)]
    pub kv_cache_mb: Option<usize>,
    /// Prompt tokens a step prefills beside the streams it decodes (alone, a prompt goes through
    /// 512 at a time): more gets a new request its first token sooner, fewer keeps the running
    /// streams' inter-token latency down.
    #[arg(long, default_value_t = 32)]
    pub prefill_chunk_tokens: usize,
    /// Memory (MiB) for the KV of prompt prefixes shared by requests (system prompt, a camera
    /// frame sent again), evicted least recently used first; 0 turns the prefix cache off.
    #[arg(long, default_value_t = 256)]
    pub prefix_cache_mb: usize,
    #[arg(long, default_value_t = 32 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// All audio of one request together (every clip), in seconds.
    #[arg(long, default_value_t = 60.0)]
    pub max_audio_s: f64,
    /// Largest image or frame, width × height.
    #[arg(long, default_value_t = 4096 * 4096)]
    pub max_image_pixels: u64,
    /// Largest width or height of an image or frame.
    #[arg(long, default_value_t = 16_384)]
    pub max_image_side: u32,
    /// Largest min_pixels / max_pixels a request may ask the image resize for.
    #[arg(long, default_value_t = 12_845_056)]
    pub max_resized_pixels: u64,
    /// Prompt tokens (after templating) plus max_new_tokens; default: the model's
    /// max_position_embeddings (larger values are capped at it).
    #[arg(long)]
    pub max_context_tokens: Option<usize>,
    /// Most frames (or chat images) per request.
    #[arg(long, default_value_t = 16)]
    pub max_frames: usize,
    /// Cap on a request's max_new_tokens / max_tokens.
    #[arg(long, default_value_t = 1024)]
    pub max_new_tokens: usize,
    /// max_new_tokens of requests that name none.
    #[arg(long, default_value_t = 512)]
    pub default_max_new_tokens: usize,
    /// Longest text of one request (prompts, messages), in bytes.
    #[arg(long, default_value_t = 64 * 1024)]
    pub max_text_bytes: usize,
    /// Requests unfinished after this are cancelled (504).
    #[arg(long, default_value_t = 300.0)]
    pub request_timeout_s: f64,
    /// A connection must send a whole request head within this long of opening or of its last
    /// response; idle keep-alive connections are closed after it too.
    #[arg(long, default_value_t = 10.0)]
    pub header_timeout_s: f64,
    /// A request body must arrive whole within this long of its head (408 otherwise).
    #[arg(long, default_value_t = 60.0)]
    pub body_timeout_s: f64,
    /// Open connections at once; one more is answered 503 and closed.
    #[arg(long, default_value_t = 512)]
    pub max_connections: usize,
    /// On SIGINT/SIGTERM, in-flight requests may finish for this long before they are cancelled.
    #[arg(long, default_value_t = 30.0)]
    pub drain_timeout_s: f64,
    /// Require `Authorization: Bearer <KEY>` on every route but /health (WebSocket included).
    #[arg(long, env = "ECHOVLA_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Allow browsers on this origin (repeatable; `*` for any). CORS is off without it.
    #[arg(long = "cors-origin")]
    pub cors_origins: Vec<String>,
    /// Do not serve the playground page at `/` (an API-only server).
    #[arg(long)]
    pub no_playground: bool,
    /// Log lines as JSON objects instead of text.
    #[arg(long)]
    pub log_json: bool,
    #[command(flatten)]
    pub ws: super::serve_ws::WsArgs,
    #[command(flatten)]
    pub checks: super::checks::PlanCheckArgs,
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    init_tracing(args.log_json);
    let config = ServerConfig {
        limits: Limits {
            max_body_bytes: args.max_body_bytes,
            max_audio_s: positive("--max-audio-s", args.max_audio_s)?,
            max_image_pixels: args.max_image_pixels,
            max_image_side: args.max_image_side,
            max_resized_pixels: args.max_resized_pixels,
            max_frames: args.max_frames,
            max_new_tokens: args.max_new_tokens,
            default_max_new_tokens: args.default_max_new_tokens,
            max_text_bytes: args.max_text_bytes,
            max_context_tokens: args.max_context_tokens,
            request_timeout: seconds("--request-timeout-s", args.request_timeout_s)?,
            header_timeout: seconds("--header-timeout-s", args.header_timeout_s)?,
            body_timeout: seconds("--body-timeout-s", args.body_timeout_s)?,
            max_connections: args.max_connections.max(1),
        },
        engine: EngineConfig {
            queue_capacity: args.queue_capacity.max(1),
            max_batch_size: args.max_batch_size.max(1),
            kv_cache_bytes: args.kv_cache_mb.map(|mb| mb.saturating_mul(1 << 20)),
            prefill_chunk_tokens: args.prefill_chunk_tokens.max(1),
            ..EngineConfig::default()
        },
        drain_timeout: seconds("--drain-timeout-s", args.drain_timeout_s)?,
        served_model_name: args.served_model_name.clone(),
        ws: args.ws.limits()?,
        api_key: ApiKey::new(args.api_key.as_deref()),
        cors_origins: args.cors_origins.clone(),
        playground: !args.no_playground,
    };
    // A bad origin is a startup error, not a silently open or closed server.
    crate::server::auth::cors_layer(&config.cors_origins)?;
    if !config.api_key.is_set() && !is_loopback(&args.host) {
        tracing::warn!(host = %args.host, "serving beyond loopback without --api-key: anyone who can reach the port can use the model");
    }
    let device = args.model.device()?;
    let load_options = args.model.load_options()?;
    let model = args.model.model.clone();
    let frame = args.trajectory_frame;
    let prefix_cache_bytes = args.prefix_cache_mb.saturating_mul(1 << 20);
    let plan_checks = args.checks.config()?;
    let load = move || {
        let mut pipeline =
            Pipeline::open(model.as_deref(), &device, &load_options).map_err(|e| e.to_string())?;
        if pipeline.is_demo() {
            tracing::warn!("{}", crate::pipeline::DEMO_NOTICE);
        }
        pipeline.plan_frame = frame;
        pipeline.prefix_cache = PrefixCache::new(prefix_cache_bytes);
        pipeline.plan_checks = plan_checks;
        PipelineBackend::new(pipeline).map_err(|e| e.to_string())
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        let addr = format!("{}:{}", args.host, args.port);
        let listener = tokio::net::TcpListener::bind(&addr)
            .await
            .with_context(|| format!("cannot listen on {addr}"))?;
        let addr = listener.local_addr().map_or(addr, |a| a.to_string());
        tracing::info!(%addr, "listening; loading the model");
        let server = Server::new(config, load);
        let engine = server.engine().clone();
        // A server whose model cannot load only ever answers 503: stop it, and say why.
        let load_failure = Arc::new(Mutex::new(None));
        let failure = load_failure.clone();
        let stop = async move {
            tokio::select! {
                () = shutdown::signal() => {}
                message = load_failed(&engine) => {
                    *failure.lock().unwrap_or_else(|p| p.into_inner()) = Some(message);
                }
            }
        };
        server.serve(listener, stop).await.context("server error")?;
        let failure = load_failure
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take();
        match failure {
            Some(message) => anyhow::bail!("the model failed to load: {message}"),
            None => Ok(()),
        }
    })
}

/// Resolves with the error once the engine's model load has failed.
async fn load_failed(engine: &Engine) -> String {
    loop {
        if let EngineState::Failed(message) = engine.state() {
            return message;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn positive(flag: &str, v: f64) -> anyhow::Result<f64> {
    anyhow::ensure!(
        v.is_finite() && v > 0.0,
        "{flag} must be a positive number, got {v}"
    );
    Ok(v)
}

/// A positive duration flag, at most a year (`Duration::from_secs_f64` panics past its range).
pub(super) fn seconds(flag: &str, v: f64) -> anyhow::Result<Duration> {
    const YEAR_S: f64 = 365.0 * 24.0 * 3600.0;
    anyhow::ensure!(v <= YEAR_S, "{flag} must be at most {YEAR_S} s, got {v}");
    Ok(Duration::from_secs_f64(positive(flag, v)?))
}

fn init_tracing(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,tower_http=info"));
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(ansi)
        .with_writer(std::io::stderr);
    // A second initialisation (never in the CLI) would only mean logs already go somewhere.
    let _ = if json {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
}

/// Whether a `--host` only accepts local connections.
fn is_loopback(host: &str) -> bool {
    host == "localhost"
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}
