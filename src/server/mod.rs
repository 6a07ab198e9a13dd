//! The HTTP server: routes → validation → the engine's queue → streamed or whole responses.
//!
//! `plan_api` and `chat_api` parse and validate (`validation`, `media`), submit to the
//! [`Engine`](crate::engine::Engine), and write JSON or SSE (`sse`); `error` maps every failure to a
//! status in one place; `metrics` keeps this server's Prometheus series; `shutdown` drains on
//! SIGINT/SIGTERM.

pub mod auth;
mod body;
mod chat_api;
pub mod conn;
pub mod error;
pub mod limits;
mod media;
mod meta_api;
pub mod metrics;
pub mod openai;
mod plan_api;
pub mod playground;
mod request_id;
pub mod shutdown;
mod sse;
pub mod validation;
pub mod ws;

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use axum::extract::DefaultBodyLimit;
use axum::http::Request;
use axum::routing::{get, post};
use axum::Router;
use tower::ServiceBuilder;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::{DefaultOnResponse, TraceLayer};

pub use auth::ApiKey;
pub use limits::Limits;
pub use metrics::Metrics;
pub use plan_api::parse_plan_json;

use crate::engine::{Backend, CancelReason, Engine, EngineConfig};

#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub limits: Limits,
    pub engine: EngineConfig,
    /// After SIGINT/SIGTERM, in-flight requests may finish for this long; then they are cancelled.
    pub drain_timeout: Duration,
    /// The model id clients see; the checkpoint directory's name when `None`.
    pub served_model_name: Option<String>,
    /// WebSocket sessions (`/v1/stream`).
    pub ws: ws::WsLimits,
    /// Required on every route but `/health` when set.
    pub api_key: ApiKey,
    /// Origins browsers may call from; empty: no CORS headers (browsers refuse cross-origin calls).
    pub cors_origins: Vec<String>,
    /// Serve the playground page at `/` (`--no-playground` turns it off).
    pub playground: bool,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            limits: Limits::default(),
            engine: EngineConfig::default(),
            drain_timeout: Duration::from_secs(30),
            served_model_name: None,
            ws: ws::WsLimits::default(),
            api_key: ApiKey::default(),
            cors_origins: Vec::new(),
            playground: true,
        }
    }
}

/// What every handler sees.
#[derive(Clone)]
pub struct AppState {
    pub engine: Engine,
    pub limits: Arc<Limits>,
    pub metrics: Metrics,
    pub ws: ws::WsState,
    served_model_name: Option<Arc<str>>,
    started_unix: u64,
    api_key: ApiKey,
    cors_origins: Arc<[String]>,
    playground: bool,
}

impl AppState {
    /// The model id in responses (empty while loading).
    pub fn model_name(&self) -> String {
        match &self.served_model_name {
            Some(name) => name.to_string(),
            None => self.engine.model_name().unwrap_or_default(),
        }
    }
}

/// A server whose model is loading (or loaded) on the engine's worker thread.
pub struct Server {
    state: AppState,
    drain_timeout: Duration,
}

impl Server {
    /// Starts the engine; `load` runs on its worker thread while the server already answers (503).
    pub fn new<B, F>(config: ServerConfig, load: F) -> Server
    where
        B: Backend,
        F: FnOnce() -> Result<B, String> + Send + 'static,
    {
        let metrics = Metrics::new();
        // One source of limits: the pipeline checks what validation checked.
        let mut engine_config = config.engine.clone();
        engine_config.request_limits = Some(config.limits.request_limits());
        let engine = Engine::start(&engine_config, &metrics.registry, load);
        Server {
            state: AppState {
                engine,
                limits: Arc::new(config.limits),
                metrics,
                ws: ws::WsState::new(config.ws),
                served_model_name: config.served_model_name.map(Arc::from),
                started_unix: unix_now(),
                api_key: config.api_key,
                cors_origins: config.cors_origins.into(),
                playground: config.playground,
            },
            drain_timeout: config.drain_timeout,
        }
    }

    pub fn engine(&self) -> &Engine {
        &self.state.engine
    }

    pub fn router(&self) -> Router {
        router(self.state.clone())
    }

    /// Serves until `shutdown` resolves, then drains: new requests get 503, in-flight ones have
    /// `drain_timeout` to finish before they are cancelled, and the worker thread is stopped.
    pub async fn serve(
        self,
        listener: tokio::net::TcpListener,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> std::io::Result<()> {
        let engine = self.state.engine.clone();
        let drain = self.drain_timeout;
        let (stopping_tx, mut stopping_rx) = tokio::sync::watch::channel(false);
        let graceful = {
            let engine = engine.clone();
            async move {
                shutdown.await;
                tracing::info!(
                    drain_s = drain.as_secs_f64(),
                    "shutting down: draining in-flight requests"
                );
                engine.begin_drain();
                let _ = stopping_tx.send(true);
                tokio::spawn(async move {
                    tokio::time::sleep(drain).await;
                    engine.cancel_all(CancelReason::Shutdown);
                });
            }
        };
        let conn_limits = conn::ConnLimits::from(&*self.state.limits);
        let server = conn::serve(listener, self.router(), conn_limits, graceful);
        // A client that stops reading can hold its connection open forever: stop waiting for it.
        let hard_stop = async move {
            if stopping_rx.wait_for(|s| *s).await.is_err() {
                std::future::pending::<()>().await;
            }
            tokio::time::sleep(drain + Duration::from_secs(5)).await;
        };
        let result = tokio::select! {
            r = server => r,
            () = hard_stop => {
                tracing::warn!("connections still open after the drain deadline; closing");
                Ok(())
            }
        };
        engine.begin_drain();
        engine.cancel_all(CancelReason::Shutdown);
        let worker = engine.clone();
        let stopped =
            tokio::task::spawn_blocking(move || worker.wait_stopped(Duration::from_secs(10)))
                .await
                .unwrap_or(false);
        if !stopped {
            tracing::warn!(
                "the model worker did not stop in time (a long prefill or load); exiting anyway"
            );
        }
        tracing::info!("server stopped");
        result
    }
}

/// All routes with their layers: request id, tracing, metrics, body limit, JSON fallbacks.
pub fn router(state: AppState) -> Router {
    let body_limit = state.limits.max_body_bytes;
    let limits = state.limits.clone();
    let metrics = state.metrics.clone();
    let api_key = state.api_key.clone();
    // Checked when the server is configured (`echovla serve` refuses a bad origin); a bad one here
    // means no CORS, the safe side.
    let cors = auth::cors_layer(&state.cors_origins).unwrap_or_else(|e| {
        tracing::error!(error = %e, "CORS disabled");
        None
    });
    let page = if state.playground {
        Router::new()
            .route("/", get(playground::index))
            .route("/playground/{name}", get(playground::asset))
    } else {
        Router::new()
    };
    let api = page
        .route("/v1/plan", post(plan_api::handle))
        .route("/v1/chat/completions", post(chat_api::handle))
        .route("/v1/stream", get(ws::handle))
        .route("/v1/models", get(meta_api::models))
        .route("/health", get(meta_api::health))
        .route("/ready", get(meta_api::ready))
        .route("/metrics", get(meta_api::metrics))
        .fallback(meta_api::not_found)
        .method_not_allowed_fallback(meta_api::method_not_allowed)
        .with_state(state);
    let routes = api
        .layer(axum::middleware::from_fn_with_state(
            limits,
            conn::body_deadline,
        ))
        // Before the body is read; inside the metrics so that refusals are counted.
        .layer(axum::middleware::from_fn_with_state(
            api_key,
            auth::require_key,
        ))
        .layer(axum::middleware::from_fn_with_state(
            metrics,
            metrics::track,
        ));
    // Outermost: a browser's preflight carries no credentials and is answered here.
    let routes = match cors {
        Some(cors) => routes.layer(cors),
        None => routes,
    };
    routes
    .layer(DefaultBodyLimit::max(body_limit))
        .layer(
            ServiceBuilder::new()
                .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
                .layer(TraceLayer::new_for_http().make_span_with(|req: &Request<_>| {
                    let id = req
                        .headers()
                        .get("x-request-id")
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or("");
                    tracing::info_span!("request", request_id = %id, method = %req.method(), path = %req.uri().path())
                }).on_response(DefaultOnResponse::new().level(tracing::Level::INFO)))
                .layer(PropagateRequestIdLayer::x_request_id()),
        )
}

pub(crate) fn unix_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}
