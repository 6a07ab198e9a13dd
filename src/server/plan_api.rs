//! `POST /v1/plan`: a camera image (or frames), a spoken command and optional text, as
//! `multipart/form-data` or JSON with base64 fields; answers the generated text and its parsed plan,
//! or Server-Sent Events (`token`… then `plan`) with `?stream=true`.

use axum::extract::{FromRequest, Multipart, RawQuery, Request, State};
use axum::http::HeaderMap;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};

use super::body::{media_type, read_body};
use super::error::ApiError;
use super::media::{decode_base64, MediaKind};
use super::request_id::RequestId;
use super::sse::{self, json_event, EventWriter};
use super::validation::{check_plan, OptionsJson, RawMedia, RawPlan};
use super::AppState;
use crate::engine::{Completion, EngineError, Submission, Task};
use crate::generate::{FinishReason, Usage};
use crate::pipeline::Timings;
use crate::plan::ego::EgoState;
use crate::plan::timing::InputTimes;
use crate::plan::Plan;

/// The JSON form of a plan request.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PlanJson {
    /// Base64 (or a `data:` URL) of a JPEG/PNG/WebP/BMP camera image.
    image: Option<String>,
    /// Camera frames, oldest first (instead of `image`).
    #[serde(default)]
    frames: Vec<String>,
    /// Base64 of a WAV file.
    audio: Option<String>,
    prompt: Option<String>,
    system: Option<String>,
    #[serde(default)]
    options: OptionsJson,
    /// The car's state at the frame.
    ego: Option<EgoState>,
    /// The inputs' timestamps on the client's clock.
    #[serde(default)]
    timing: InputTimes,
}

#[derive(Debug, Serialize)]
pub struct PlanResponse {
    pub id: String,
    pub object: &'static str,
    pub created: u64,
    pub model: String,
    pub text: String,
    pub plan: Plan,
    pub finish_reason: FinishReason,
    pub usage: Usage,
    pub timings: Timings,
}

impl PlanResponse {
    fn new(id: &str, created: u64, model: String, c: Completion) -> Self {
        Self {
            id: format!("plan-{id}"),
            object: "plan",
            created,
            model,
            text: c.generation.text,
            plan: c.plan,
            finish_reason: c.generation.finish_reason,
            usage: c.generation.usage,
            timings: c.generation.timings,
        }
    }
}

pub async fn handle(
    State(app): State<AppState>,
    RequestId(id): RequestId,
    RawQuery(query): RawQuery,
    headers: HeaderMap,
    request: Request,
) -> Result<Response, ApiError> {
    let stream = stream_flag(query.as_deref())?;
    let raw = match media_type(&headers).as_deref() {
        Some("multipart/form-data") => read_multipart(request, &app).await?,
        Some("application/json") => read_json(request, &app).await?,
        other => {
            return Err(ApiError::unsupported(format!(
            "Content-Type {} is not accepted here: send multipart/form-data or application/json",
            other.unwrap_or("(none)")
        )))
        }
    };
    // A full queue refuses before the work below.
    app.engine.check_admission()?;
    let limits = app.limits.clone();
    let engine = app.engine.clone();
    // Validation and preprocessing (media decoding, resizing, log-mel, templating, token counting)
    // on the blocking pool: the model's thread only runs the model.
    let (task, deadline) = tokio::task::spawn_blocking(move || -> Result<_, ApiError> {
        let (request, deadline) = check_plan(raw, &limits)?;
        let task = match engine.preprocessor()? {
            Some(pre) => Task::Prepared(Box::new(pre.prepare_plan(&request)?)),
            None => Task::Plan(Box::new(request)),
        };
        Ok((task, deadline))
    })
    .await
    .map_err(|e| ApiError::internal(format!("request validation did not finish: {e}")))??;
    let job = app.engine.submit(Submission {
        id: id.clone(),
        task,
        deadline: Some(deadline),
    })?;
    let model = app.model_name();
    let created = super::unix_now();
    if stream {
        let writer = PlanEvents { id, created, model };
        return Ok(sse::respond(job, writer, Vec::new()).into_response());
    }
    let completion = job.finish().await?;
    Ok(Json(PlanResponse::new(&id, created, model, completion)).into_response())
}

struct PlanEvents {
    id: String,
    created: u64,
    model: String,
}

#[derive(Serialize)]
struct TokenEvent {
    text: String,
}

impl EventWriter for PlanEvents {
    fn token(&mut self, text: String) -> axum::response::sse::Event {
        json_event(Some("token"), &TokenEvent { text })
    }

    fn done(&mut self, result: Result<Completion, EngineError>) -> Vec<axum::response::sse::Event> {
        let event = match result {
            Ok(c) => json_event(
                Some("plan"),
                &PlanResponse::new(&self.id, self.created, self.model.clone(), c),
            ),
            Err(e) => json_event(Some("error"), &ApiError::from(e).body()),
        };
        vec![event]
    }
}

/// `?stream=true|false` (also `1`/`0`); any other parameter is refused.
fn stream_flag(query: Option<&str>) -> Result<bool, ApiError> {
    let mut stream = false;
    for pair in query.unwrap_or("").split('&').filter(|p| !p.is_empty()) {
        let (key, value) = pair.split_once('=').unwrap_or((pair, "true"));
        match (key, value) {
            ("stream", "true" | "1") => stream = true,
            ("stream", "false" | "0") => stream = false,
            ("stream", v) => {
                return Err(ApiError::invalid(format!(
                    "stream must be true or false, got {v:?}"
                )))
            }
            (k, _) => return Err(ApiError::invalid(format!("unknown query parameter {k:?}"))),
        }
    }
    Ok(stream)
}

async fn read_json(request: Request, app: &AppState) -> Result<RawPlan, ApiError> {
    let body = read_body(request, app).await?;
    parse_plan_json(&body)
}

/// A JSON plan body → its raw parts (base64 decoded, nothing else checked yet: [`check_plan`] next).
/// Public for the fuzz target `plan_request`.
pub fn parse_plan_json(body: &[u8]) -> Result<RawPlan, ApiError> {
    let json: PlanJson = serde_json::from_slice(body)
        .map_err(|e| ApiError::invalid(format!("invalid JSON body: {e}")))?;
    let media = |field: String, value: String, kind: MediaKind| -> Result<RawMedia, ApiError> {
        Ok(RawMedia {
            bytes: decode_base64(&field, &value, kind)?,
            origin: field,
        })
    };
    Ok(RawPlan {
        image: json
            .image
            .map(|v| media("image".into(), v, MediaKind::Image))
            .transpose()?,
        frames: json
            .frames
            .into_iter()
            .enumerate()
            .map(|(i, v)| media(format!("frames[{i}]"), v, MediaKind::Image))
            .collect::<Result<_, _>>()?,
        audio: json
            .audio
            .map(|v| media("audio".into(), v, MediaKind::Audio))
            .transpose()?,
        prompt: json.prompt,
        system: json.system,
        options: json.options,
        ego: json.ego,
        timing: json.timing,
    })
}

async fn read_multipart(request: Request, app: &AppState) -> Result<RawPlan, ApiError> {
    let mut multipart = Multipart::from_request(request, app)
        .await
        .map_err(|e| ApiError::invalid(format!("invalid multipart request: {}", e.body_text())))?;
    let mut raw = RawPlan::default();
    let mut seen = std::collections::HashSet::new();
    loop {
        let field = match multipart.next_field().await {
            Ok(Some(field)) => field,
            Ok(None) => break,
            Err(e) => return Err(multipart_error(e, app)),
        };
        let name = field.name().unwrap_or("").to_string();
        let bytes = field
            .bytes()
            .await
            .map_err(|e| multipart_error(e, app))?
            .to_vec();
        match name.as_str() {
            "image" => set_once(
                &mut raw.image,
                "image",
                RawMedia {
                    origin: "image".into(),
                    bytes,
                },
            )?,
            "audio" => set_once(
                &mut raw.audio,
                "audio",
                RawMedia {
                    origin: "audio".into(),
                    bytes,
                },
            )?,
            "frame" => {
                let origin = format!("frame[{}]", raw.frames.len());
                raw.frames.push(RawMedia { origin, bytes });
            }
            "prompt" => set_once(&mut raw.prompt, "prompt", utf8("prompt", bytes)?)?,
            "system" => set_once(&mut raw.system, "system", utf8("system", bytes)?)?,
            "options" | "ego" | "timing" => {
                if !seen.insert(name.clone()) {
                    return Err(ApiError::invalid(format!(
                        "the part `{name}` appears twice"
                    )));
                }
                let invalid = |e: serde_json::Error| {
                    ApiError::invalid(format!("{name}: invalid JSON: {e}"))
                };
                match name.as_str() {
                    "options" => raw.options = serde_json::from_slice(&bytes).map_err(invalid)?,
                    "ego" => raw.ego = Some(serde_json::from_slice(&bytes).map_err(invalid)?),
                    _ => raw.timing = serde_json::from_slice(&bytes).map_err(invalid)?,
                }
            }
            "" => return Err(ApiError::invalid("a multipart part has no name")),
            other => {
                return Err(ApiError::invalid(format!(
                    "unknown part {other:?} (expected image, frame, audio, prompt, system, options, ego, timing)"
                )))
            }
        }
    }
    Ok(raw)
}

fn set_once<T>(slot: &mut Option<T>, name: &str, value: T) -> Result<(), ApiError> {
    if slot.replace(value).is_some() {
        return Err(ApiError::invalid(format!(
            "the part `{name}` appears twice"
        )));
    }
    Ok(())
}

fn utf8(name: &str, bytes: Vec<u8>) -> Result<String, ApiError> {
    String::from_utf8(bytes).map_err(|e| {
        ApiError::invalid(format!(
            "{name}: not valid UTF-8 (invalid byte at offset {})",
            e.utf8_error().valid_up_to()
        ))
    })
}

fn multipart_error(e: axum::extract::multipart::MultipartError, app: &AppState) -> ApiError {
    if e.status() == axum::http::StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::too_large(format!(
            "the request body exceeds the limit of {} bytes",
            app.limits.max_body_bytes
        ))
    } else {
        ApiError::invalid(format!("malformed multipart body: {}", e.body_text()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_query() {
        assert_eq!(stream_flag(None).ok(), Some(false));
        assert_eq!(stream_flag(Some("stream=true")).ok(), Some(true));
        assert_eq!(stream_flag(Some("stream=0")).ok(), Some(false));
        assert!(stream_flag(Some("stream=maybe")).is_err());
        assert!(stream_flag(Some("streem=true")).is_err());
    }
}
