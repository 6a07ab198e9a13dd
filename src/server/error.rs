//! The one place where failures become HTTP statuses: `{"error": {"code", "message"}}` bodies, a
//! `Retry-After` on 429, and the code doubling as a metric label.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;

use crate::engine::{CancelReason, EngineError};
use crate::pipeline::PipelineError;

/// What went wrong, as clients (and the metrics) see it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// Malformed request: syntax, encoding, unknown or missing fields.
    InvalidRequest,
    /// An API key is configured and the request did not carry it.
    Unauthorized,
    /// The request body did not arrive in time.
    RequestTimeout,
    /// The body, an audio clip, an image or a frame count is over its limit.
    PayloadTooLarge,
    /// Wrong `Content-Type`, or a media format the server does not read.
    UnsupportedMediaType,
    /// Well-formed but unusable: corrupt media, options out of range.
    Unprocessable,
    /// The model's plan failed its kinematic check and the server rejects such plans
    /// (`--on-infeasible reject`).
    InfeasiblePlan,
    NotFound,
    ModelNotFound,
    MethodNotAllowed,
    QueueFull,
    Loading,
    ModelUnavailable,
    ShuttingDown,
    DeadlineExceeded,
    /// The server's own fault (a contained panic, a compute failure).
    Internal,
}

impl ErrorKind {
    pub fn status(self) -> StatusCode {
        match self {
            ErrorKind::InvalidRequest => StatusCode::BAD_REQUEST,
            ErrorKind::Unauthorized => StatusCode::UNAUTHORIZED,
            ErrorKind::RequestTimeout => StatusCode::REQUEST_TIMEOUT,
            ErrorKind::PayloadTooLarge => StatusCode::PAYLOAD_TOO_LARGE,
            ErrorKind::UnsupportedMediaType => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ErrorKind::Unprocessable | ErrorKind::InfeasiblePlan => {
                StatusCode::UNPROCESSABLE_ENTITY
            }
            ErrorKind::NotFound | ErrorKind::ModelNotFound => StatusCode::NOT_FOUND,
            ErrorKind::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ErrorKind::QueueFull => StatusCode::TOO_MANY_REQUESTS,
            ErrorKind::Loading | ErrorKind::ModelUnavailable | ErrorKind::ShuttingDown => {
                StatusCode::SERVICE_UNAVAILABLE
            }
            ErrorKind::DeadlineExceeded => StatusCode::GATEWAY_TIMEOUT,
            ErrorKind::Internal => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    pub fn code(self) -> &'static str {
        match self {
            ErrorKind::InvalidRequest => "invalid_request",
            ErrorKind::Unauthorized => "unauthorized",
            ErrorKind::RequestTimeout => "request_timeout",
            ErrorKind::PayloadTooLarge => "payload_too_large",
            ErrorKind::UnsupportedMediaType => "unsupported_media_type",
            ErrorKind::Unprocessable => "unprocessable",
            ErrorKind::InfeasiblePlan => "infeasible_plan",
            ErrorKind::NotFound => "not_found",
            ErrorKind::ModelNotFound => "model_not_found",
            ErrorKind::MethodNotAllowed => "method_not_allowed",
            ErrorKind::QueueFull => "queue_full",
            ErrorKind::Loading => "loading",
            ErrorKind::ModelUnavailable => "model_unavailable",
            ErrorKind::ShuttingDown => "shutting_down",
            ErrorKind::DeadlineExceeded => "deadline_exceeded",
            ErrorKind::Internal => "internal_error",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    pub kind: ErrorKind,
    pub message: String,
    pub retry_after_s: Option<u64>,
}

impl ApiError {
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        Self {
            kind,
            message: message.into(),
            retry_after_s: None,
        }
    }

    pub fn invalid(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::InvalidRequest, message)
    }

    pub fn request_timeout(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::RequestTimeout, message)
    }

    pub fn too_large(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::PayloadTooLarge, message)
    }

    pub fn unsupported(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::UnsupportedMediaType, message)
    }

    pub fn unprocessable(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Unprocessable, message)
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Internal, message)
    }

    pub fn status(&self) -> StatusCode {
        self.kind.status()
    }

    /// The JSON body (also the `data` of an SSE `error` event).
    pub fn body(&self) -> ErrorBody {
        ErrorBody {
            error: ErrorDetail {
                code: self.kind.code().to_string(),
                message: self.message.clone(),
            },
        }
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.kind.code(), self.message)
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Clone, Serialize)]
pub struct ErrorDetail {
    pub code: String,
    pub message: String,
}

impl From<EngineError> for ApiError {
    fn from(e: EngineError) -> Self {
        let message = e.to_string();
        let kind = match &e {
            EngineError::QueueFull { retry_after_s, .. } => {
                return ApiError {
                    kind: ErrorKind::QueueFull,
                    message,
                    retry_after_s: Some(*retry_after_s),
                }
            }
            EngineError::Loading => ErrorKind::Loading,
            EngineError::LoadFailed(_) | EngineError::WorkerGone => ErrorKind::ModelUnavailable,
            EngineError::ShuttingDown | EngineError::Cancelled(CancelReason::Shutdown) => {
                ErrorKind::ShuttingDown
            }
            EngineError::DeadlineExceeded => ErrorKind::DeadlineExceeded,
            // Only seen by a client still listening, which then did not cause it.
            EngineError::Cancelled(_) => ErrorKind::ShuttingDown,
            EngineError::Backend(b) if b.is_too_large() => ErrorKind::PayloadTooLarge,
            EngineError::Backend(b) if matches!(**b, PipelineError::InfeasiblePlan(_)) => {
                ErrorKind::InfeasiblePlan
            }
            EngineError::Backend(b) if b.is_client_error() => ErrorKind::Unprocessable,
            EngineError::Backend(_) | EngineError::Panicked(_) => ErrorKind::Internal,
        };
        ApiError::new(kind, message)
    }
}

/// A pipeline error of the validation stage (preprocessing): mapped as the engine maps the
/// backend's, so a request gets the same status whichever side refused it.
impl From<PipelineError> for ApiError {
    fn from(e: PipelineError) -> Self {
        ApiError::from(EngineError::from(e))
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if self.kind == ErrorKind::Internal {
            tracing::error!(error = %self.message, "request failed on the server's side");
        } else {
            tracing::info!(code = self.kind.code(), error = %self.message, "request refused");
        }
        let mut response = (self.status(), Json(self.body())).into_response();
        if let Some(s) = self.retry_after_s {
            if let Ok(v) = HeaderValue::from_str(&s.to_string()) {
                response.headers_mut().insert(header::RETRY_AFTER, v);
            }
        }
        response.extensions_mut().insert(self.kind);
        response
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::kinematics::KinematicsError;

    #[test]
    fn engine_errors_map_to_statuses() {
        let full = ApiError::from(EngineError::QueueFull {
            capacity: 2,
            retry_after_s: 7,
        });
        assert_eq!(full.status(), StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(full.retry_after_s, Some(7));
        let client = ApiError::from(EngineError::from(PipelineError::InvalidRequest("x".into())));
        assert_eq!(client.status(), StatusCode::UNPROCESSABLE_ENTITY);
        let rejected = ApiError::from(EngineError::from(PipelineError::InfeasiblePlan(
            KinematicsError::Rejected {
                summary: "infeasible: speed 40.00 m/s > 36.10 at waypoint 1".into(),
            },
        )));
        assert_eq!(rejected.status(), StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(rejected.kind.code(), "infeasible_plan");
        assert!(
            rejected.message.contains("speed 40.00"),
            "{}",
            rejected.message
        );
        assert_eq!(
            ApiError::from(EngineError::Loading).status(),
            StatusCode::SERVICE_UNAVAILABLE
        );
        assert_eq!(
            ApiError::from(EngineError::ShuttingDown).status(),
            StatusCode::SERVICE_UNAVAILABLE
        );
        assert_eq!(
            ApiError::from(EngineError::Panicked("boom".into())).status(),
            StatusCode::INTERNAL_SERVER_ERROR
        );
    }

    #[test]
    fn server_faults_are_500_and_not_the_clients() {
        let parser = crate::plan::PlanParser::new(crate::plan::Frame::default(), f64::NAN)
            .err()
            .map(PipelineError::from);
        for fault in [Some(PipelineError::ServerFault("grammar".into())), parser] {
            let e = EngineError::from(fault.expect("a NaN spacing is refused"));
            // The worker's metrics label comes from this.
            assert!(!e.is_client_error(), "{e}");
            let api = ApiError::from(e);
            assert_eq!(api.status(), StatusCode::INTERNAL_SERVER_ERROR, "{api}");
            assert_eq!(api.kind.code(), "internal_error");
        }
        let unauthorized = ApiError::new(ErrorKind::Unauthorized, "key").into_response();
        assert_eq!(unauthorized.status(), StatusCode::UNAUTHORIZED);
    }

    #[test]
    fn the_response_carries_retry_after_and_the_json_shape() {
        let mut e = ApiError::new(ErrorKind::QueueFull, "full");
        e.retry_after_s = Some(3);
        let response = e.into_response();
        assert_eq!(response.status(), StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(response.headers()[header::RETRY_AFTER], "3");
        let body = serde_json::to_value(ApiError::invalid("bad").body()).unwrap_or_default();
        assert_eq!(body["error"]["code"], "invalid_request");
        assert_eq!(body["error"]["message"], "bad");
    }
}
