//! Optional API key (`--api-key` / `ECHOVLA_API_KEY`): every route but `/health` and the playground's
//! files — the WebSocket upgrade of `/v1/stream` included — needs `Authorization: Bearer <key>`,
//! else 401. Browsers cannot set headers on a WebSocket, so the upgrade may instead offer the
//! subprotocols `echovla, bearer.<key>` (as Kubernetes' API server takes a token); the server picks
//! `echovla`. The key is
//! compared in constant time, so response timing does not reveal how much of a guess was right.
//! CORS is off unless origins are configured (`--cors-origin`).

use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, Method};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use subtle::ConstantTimeEq;
use tower_http::cors::{AllowOrigin, CorsLayer};

use super::error::{ApiError, ErrorKind};

/// The routes a load balancer or orchestrator probes without credentials.
const OPEN_PATHS: [&str; 1] = ["/health"];
/// The route whose clients may carry the key in a subprotocol.
const WEBSOCKET_PATH: &str = "/v1/stream";

/// The configured key, if any.
#[derive(Clone, Default)]
pub struct ApiKey(Option<Arc<[u8]>>);

impl std::fmt::Debug for ApiKey {
    // Never print the key itself (the config is logged at startup).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() {
            "ApiKey(set)"
        } else {
            "ApiKey(none)"
        })
    }
}

impl ApiKey {
    /// `None` or an empty key: no authentication.
    pub fn new(key: Option<&str>) -> Self {
        Self(
            key.filter(|k| !k.is_empty())
                .map(|k| Arc::from(k.as_bytes())),
        )
    }

    pub fn is_set(&self) -> bool {
        self.0.is_some()
    }

    /// Whether an `Authorization` header value carries this key as a bearer token.
    fn accepts(&self, authorization: Option<&HeaderValue>) -> bool {
        let Some(expected) = &self.0 else {
            return true;
        };
        authorization
            .and_then(|v| v.to_str().ok())
            .and_then(bearer_token)
            .is_some_and(|token| same_key(token, expected))
    }

    /// Whether a `Sec-WebSocket-Protocol` header offers `bearer.<this key>`.
    fn accepts_subprotocol(&self, protocols: Option<&HeaderValue>) -> bool {
        let (Some(expected), Some(protocols)) = (&self.0, protocols.and_then(|v| v.to_str().ok()))
        else {
            return false;
        };
        protocols
            .split(',')
            .filter_map(|p| p.trim().strip_prefix(SUBPROTOCOL_KEY_PREFIX))
            .any(|token| same_key(token, expected))
    }
}

/// The subprotocol a WebSocket client names itself by (selected when offered).
pub const SUBPROTOCOL: &str = "echovla";
/// The prefix of the subprotocol that carries the key.
const SUBPROTOCOL_KEY_PREFIX: &str = "bearer.";

/// `ct_eq` on slices of different lengths is false without comparing contents; the length of the
/// key is all that can leak.
fn same_key(token: &str, expected: &[u8]) -> bool {
    bool::from(token.as_bytes().ct_eq(expected))
}

/// The token of `Bearer <token>` (the scheme is case-insensitive, as RFC 7235 has it).
fn bearer_token(value: &str) -> Option<&str> {
    let (scheme, token) = value.trim().split_once(' ')?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then(|| token.trim())
        .filter(|t| !t.is_empty())
}

/// The middleware: 401 JSON (with `WWW-Authenticate: Bearer`) unless the key is right.
pub async fn require_key(State(key): State<ApiKey>, request: Request, next: Next) -> Response {
    let path = request.uri().path();
    let headers = request.headers();
    if OPEN_PATHS.contains(&path)
        || super::playground::is_page_path(path)
        || key.accepts(headers.get(header::AUTHORIZATION))
        || (path == WEBSOCKET_PATH
            && key.accepts_subprotocol(headers.get(header::SEC_WEBSOCKET_PROTOCOL)))
    {
        return next.run(request).await;
    }
    let mut response = ApiError::new(
        ErrorKind::Unauthorized,
        "this server needs an API key: send `Authorization: Bearer <key>`",
    )
    .into_response();
    response
        .headers_mut()
        .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    response
}

#[derive(Debug, thiserror::Error)]
#[error("--cors-origin {origin:?} is not a valid origin (e.g. https://app.example.com, or *)")]
pub struct CorsOriginError {
    origin: String,
}

/// The CORS layer for `origins` (`*`: any); `None` when none is configured, so browsers on other
/// origins are refused by default.
pub fn cors_layer(origins: &[String]) -> Result<Option<CorsLayer>, CorsOriginError> {
    if origins.is_empty() {
        return Ok(None);
    }
    let allow = if origins.iter().any(|o| o == "*") {
        AllowOrigin::any()
    } else {
        let values = origins
            .iter()
            .map(|o| {
                HeaderValue::from_str(o.trim_end_matches('/'))
                    .map_err(|_| CorsOriginError { origin: o.clone() })
            })
            .collect::<Result<Vec<_>, _>>()?;
        AllowOrigin::list(values)
    };
    Ok(Some(
        CorsLayer::new()
            .allow_origin(allow)
            .allow_methods([Method::GET, Method::POST])
            .allow_headers([header::AUTHORIZATION, header::CONTENT_TYPE])
            .expose_headers([
                header::RETRY_AFTER,
                header::HeaderName::from_static("x-request-id"),
            ]),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bearer_tokens_are_compared_whole() {
        let key = ApiKey::new(Some("s3cret"));
        let header = |v: &str| HeaderValue::from_str(v).ok();
        assert!(key.accepts(header("Bearer s3cret").as_ref()));
        assert!(key.accepts(header("bearer  s3cret ").as_ref()));
        for wrong in [
            "Bearer s3cre",
            "Bearer s3cret2",
            "Basic s3cret",
            "s3cret",
            "Bearer ",
        ] {
            assert!(!key.accepts(header(wrong).as_ref()), "{wrong:?}");
        }
        assert!(!key.accepts(None));
        // No key configured (or an empty one): everything passes.
        assert!(ApiKey::new(None).accepts(None));
        assert!(!ApiKey::new(Some("")).is_set());
    }

    #[test]
    fn websocket_subprotocol_carries_the_key() {
        let key = ApiKey::new(Some("s3cret"));
        let header = |v: &str| HeaderValue::from_str(v).ok();
        assert!(key.accepts_subprotocol(header("echovla, bearer.s3cret").as_ref()));
        assert!(key.accepts_subprotocol(header("bearer.s3cret").as_ref()));
        for wrong in [
            "echovla",
            "echovla, bearer.s3cre",
            "bearer s3cret",
            "s3cret",
            "",
        ] {
            assert!(
                !key.accepts_subprotocol(header(wrong).as_ref()),
                "{wrong:?}"
            );
        }
        assert!(!key.accepts_subprotocol(None));
        // Without a key the subprotocol grants nothing (and nothing is needed).
        assert!(!ApiKey::new(None).accepts_subprotocol(header("bearer.x").as_ref()));
    }

    #[test]
    fn cors_is_off_by_default_and_origins_are_checked() {
        assert!(cors_layer(&[]).is_ok_and(|l| l.is_none()));
        assert!(cors_layer(&["https://app.example.com".into()]).is_ok_and(|l| l.is_some()));
        assert!(cors_layer(&["bad\norigin".into()]).is_err());
    }
}
