//! Accepting connections with the bounds axum's `serve` leaves out: HTTP/1.1 through hyper with a
//! request-head timeout (which also closes idle keep-alive connections: hyper starts it whenever the
//! connection waits for a head), at most `max_connections` open at once (one more is answered 503 and
//! closed at once, so a few hundred slow sockets cannot starve real clients), and graceful shutdown.
//! The body's own deadline is a middleware ([`body_deadline`]), where a 408 can carry a JSON body.

use std::future::Future;
use std::pin::pin;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::Method;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Router;
use http_body_util::{BodyExt, LengthLimitError, Limited};
use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, Semaphore};

use super::error::ApiError;
use super::Limits;

/// What a connection over the cap gets before it is closed.
const BUSY: &[u8] = b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\nretry-after: 1\r\nconnection: close\r\ncontent-length: 89\r\n\r\n{\"error\":{\"code\":\"shutting_down\",\"message\":\"too many open connections; retry in a moment\"}}";

/// Connection-level bounds (see [`Limits`]).
#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    pub header_timeout: Duration,
    pub max_connections: usize,
}

impl From<&Limits> for ConnLimits {
    fn from(l: &Limits) -> Self {
        Self {
            header_timeout: l.header_timeout,
            max_connections: l.max_connections.max(1),
        }
    }
}

/// Serves `router` on `listener` until `shutdown` resolves; then stops accepting, lets every open
/// connection finish its current request, and returns once all are closed.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnLimits,
    shutdown: impl Future<Output = ()>,
) -> std::io::Result<()> {
    let permits = Arc::new(Semaphore::new(limits.max_connections));
    let (closing_tx, closing_rx) = watch::channel(false);
    let mut shutdown = pin!(shutdown);
    loop {
        let stream = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _peer)) => stream,
                Err(e) => {
                    // Per-connection failures (reset before accept) and fd exhaustion: go on, after a
                    // pause in the latter case so the loop does not spin.
                    tracing::warn!(error = %e, "accept failed");
                    if !is_connection_error(&e) {
                        tokio::time::sleep(Duration::from_millis(100)).await;
                    }
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        let Ok(permit) = permits.clone().try_acquire_owned() else {
            tracing::warn!(
                max = limits.max_connections,
                "connection refused: too many open"
            );
            tokio::spawn(refuse(stream));
            continue;
        };
        let _ = stream.set_nodelay(true);
        let service = TowerToHyperService::new(router.clone());
        let closing = closing_rx.clone();
        tokio::spawn(async move {
            let _permit = permit;
            let mut builder = http1::Builder::new();
            builder
                .timer(TokioTimer::new())
                .header_read_timeout(limits.header_timeout);
            let mut conn = pin!(builder
                .serve_connection(TokioIo::new(stream), service)
                .with_upgrades());
            tokio::select! {
                result = conn.as_mut() => {
                    if let Err(e) = result {
                        tracing::debug!(error = %e, "connection ended with an error");
                    }
                }
                () = closing_signal(closing) => {
                    conn.as_mut().graceful_shutdown();
                    let _ = conn.as_mut().await;
                }
            }
        });
    }
    drop(listener);
    let _ = closing_tx.send(true);
    // Every connection holds a permit until it closes.
    let _ = permits.acquire_many(limits.max_connections as u32).await;
    Ok(())
}

/// Resolves once shutdown begins (or the server is gone).
async fn closing_signal(mut closing: watch::Receiver<bool>) {
    let _ = closing.wait_for(|c| *c).await;
}

async fn refuse(mut stream: TcpStream) {
    let _ = tokio::time::timeout(Duration::from_secs(1), stream.write_all(BUSY)).await;
}

fn is_connection_error(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::ConnectionRefused
            | std::io::ErrorKind::ConnectionAborted
            | std::io::ErrorKind::ConnectionReset
    )
}

/// Reads a request's whole body within `body_timeout` of its head and under `max_body_bytes`, before
/// any handler sees it: a body that trickles or never ends gets 408, one too large 413. Requests that
/// carry no body (GET, the WebSocket upgrade) pass untouched.
pub async fn body_deadline(
    State(limits): State<Arc<Limits>>,
    request: Request,
    next: Next,
) -> Response {
    if matches!(
        *request.method(),
        Method::GET | Method::HEAD | Method::OPTIONS
    ) {
        return next.run(request).await;
    }
    let (parts, body) = request.into_parts();
    let read = Limited::new(body, limits.max_body_bytes).collect();
    let bytes = match tokio::time::timeout(limits.body_timeout, read).await {
        Ok(Ok(collected)) => collected.to_bytes(),
        Ok(Err(e)) => return body_error(e, &limits).into_response(),
        Err(_) => {
            return ApiError::request_timeout(format!(
                "the request body did not arrive within {} s (body_timeout)",
                limits.body_timeout.as_secs_f64()
            ))
            .into_response()
        }
    };
    next.run(Request::from_parts(parts, Body::from(bytes)))
        .await
}

fn body_error(e: axum::BoxError, limits: &Limits) -> ApiError {
    if e.is::<LengthLimitError>() {
        ApiError::too_large(format!(
            "the request body exceeds the limit of {} bytes (max_body_bytes)",
            limits.max_body_bytes
        ))
    } else {
        ApiError::invalid(format!("cannot read the request body: {e}"))
    }
}
