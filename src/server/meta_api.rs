//! The small routes: liveness, readiness, the model list, metrics, and the JSON 404/405 fallbacks.

use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;

use super::error::{ApiError, ErrorKind};
use super::openai::{ModelCard, ModelList};
use super::AppState;
use crate::engine::{EngineError, EngineState};

#[derive(Serialize)]
struct Status {
    status: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    model: Option<String>,
}

/// Live: the process answers.
pub async fn health() -> Json<serde_json::Value> {
    Json(serde_json::json!({ "status": "ok" }))
}

/// Ready: the model is loaded and the server is not draining.
pub async fn ready(State(app): State<AppState>) -> Result<Response, ApiError> {
    match app.engine.state() {
        EngineState::Ready => Ok(Json(Status {
            status: "ready",
            model: Some(app.model_name()),
        })
        .into_response()),
        EngineState::Loading => Err(EngineError::Loading.into()),
        EngineState::Failed(message) => Err(EngineError::LoadFailed(message).into()),
        EngineState::Draining => Err(EngineError::ShuttingDown.into()),
    }
}

pub async fn models(State(app): State<AppState>) -> Result<Json<ModelList>, ApiError> {
    if app.engine.model_name().is_none() {
        return Err(EngineError::Loading.into());
    }
    Ok(Json(ModelList {
        object: "list",
        data: vec![ModelCard {
            id: app.model_name(),
            object: "model",
            created: app.started_unix,
            owned_by: "echovla",
        }],
    }))
}

pub async fn metrics(State(app): State<AppState>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        app.metrics.render(),
    )
        .into_response()
}

pub async fn not_found() -> ApiError {
    ApiError::new(
        ErrorKind::NotFound,
        "no such route (see GET /v1/models, POST /v1/plan, POST /v1/chat/completions)",
    )
}

pub async fn method_not_allowed() -> ApiError {
    ApiError::new(
        ErrorKind::MethodNotAllowed,
        "this route does not take that method",
    )
}
