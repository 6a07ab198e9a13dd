//! `POST /v1/chat/completions`, OpenAI-compatible: text, `image_url` (data: URLs) and `input_audio`
//! (WAV) parts; `stream: true` gives `chat.completion.chunk` events ending in `[DONE]`.

use axum::extract::{Request, State};
use axum::http::HeaderMap;
use axum::response::sse::Event;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::Value;

use super::body::{media_type, read_body};
use super::error::{ApiError, ErrorKind};
use super::limits::Limits;
use super::media::{
    audio_duration_s, check_image, check_total_audio, decode_audio, decode_base64, parse_data_url,
    MediaKind,
};
use super::openai::{
    finish_reason, AssistantMessage, ChatChunk, ChatCompletion, ChatMessage, ChatRequest, Choice,
    ChunkChoice, ContentPart, Delta,
};
use super::request_id::RequestId;
use super::sse::{self, json_event, EventWriter};
use super::validation::{check_ego, check_options, check_text, Checked, OptionsJson};
use super::AppState;
use crate::engine::{Completion, EngineError, Submission, Task};
use crate::pipeline::driving_prompt::driving_user_text;
use crate::pipeline::request::{Conversation, MediaInput};
use crate::plan::ego::EgoState;
use crate::prompt::conversation::{Message, Part};

pub async fn handle(
    State(app): State<AppState>,
    RequestId(id): RequestId,
    headers: HeaderMap,
    request: Request,
) -> Result<Response, ApiError> {
    if media_type(&headers).as_deref() != Some("application/json") {
        return Err(ApiError::unsupported(
            "send the request as Content-Type: application/json",
        ));
    }
    let body = read_body(request, &app).await?;
    let req: ChatRequest = serde_json::from_slice(&body)
        .map_err(|e| ApiError::invalid(format!("invalid JSON body: {e}")))?;
    if let (Some(asked), Some(served)) = (
        &req.model,
        app.engine.model_name().map(|_| app.model_name()),
    ) {
        if *asked != served {
            return Err(ApiError::new(
                ErrorKind::ModelNotFound,
                format!("model {asked:?} is not served here (this server serves {served:?})"),
            ));
        }
    }
    refuse_unsupported(&req)?;
    let options = options(&req)?;
    let stream = req.stream.unwrap_or(false);
    let include_usage = req.stream_options.as_ref().is_some_and(|o| o.include_usage);
    let limits = app.limits.clone();
    let messages = req.messages;
    let ego = check_ego(req.ego)?;
    // A full queue refuses before the work below.
    app.engine.check_admission()?;
    let engine = app.engine.clone();
    // Validation and preprocessing (media, template, token counting) on the blocking pool: the
    // model's thread only runs the model.
    let (task, deadline) = tokio::task::spawn_blocking(move || -> Result<_, ApiError> {
        let Checked { options, deadline } = check_options(&options, &limits)?;
        let mut conversation = conversation(messages, &limits)?;
        if let Some(ego) = &ego {
            add_ego_context(&mut conversation, ego)?;
        }
        let task = match engine.preprocessor()? {
            Some(pre) => Task::Prepared(Box::new(pre.prepare_chat(&conversation, options, ego)?)),
            None => Task::Chat {
                conversation,
                options,
                ego,
            },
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
    let writer = ChunkWriter {
        id: format!("chatcmpl-{id}"),
        created: super::unix_now(),
        model: app.model_name(),
        include_usage,
    };
    if stream {
        let first = writer.chunk(
            Delta {
                role: Some("assistant"),
                content: Some(String::new()),
            },
            None,
        );
        let first = json_event(None, &first);
        return Ok(sse::respond(job, writer, vec![first]).into_response());
    }
    let c = job.finish().await?;
    Ok(Json(ChatCompletion {
        id: writer.id,
        object: "chat.completion",
        created: writer.created,
        model: writer.model,
        choices: vec![Choice {
            index: 0,
            message: AssistantMessage {
                role: "assistant",
                content: c.generation.text,
            },
            finish_reason: finish_reason(c.generation.finish_reason),
            logprobs: None,
        }],
        usage: c.generation.usage,
        plan: c.plan,
        timings: c.generation.timings,
    })
    .into_response())
}

/// Parameters the model cannot honour: fine at their neutral value, refused otherwise.
fn refuse_unsupported(req: &ChatRequest) -> Result<(), ApiError> {
    let refuse = |what: &str| {
        Err(ApiError::unprocessable(format!(
            "{what} is not supported by this server"
        )))
    };
    if req.n.is_some_and(|n| n != 1) {
        return refuse("n other than 1");
    }
    if req
        .stop
        .as_ref()
        .is_some_and(|s| !(s.is_null() || s.as_array().is_some_and(Vec::is_empty)))
    {
        return refuse("stop");
    }
    if req.presence_penalty.is_some_and(|p| p != 0.0)
        || req.frequency_penalty.is_some_and(|p| p != 0.0)
    {
        return refuse("presence_penalty/frequency_penalty other than 0 (use repetition_penalty)");
    }
    if req.logprobs == Some(true) || req.top_logprobs.is_some_and(|n| n > 0) {
        return refuse("logprobs");
    }
    if req.logit_bias.as_ref().is_some_and(|b| !b.is_empty()) {
        return refuse("logit_bias");
    }
    if let Some(format) = &req.response_format {
        if format.get("type").and_then(Value::as_str) != Some("text") {
            return refuse("response_format other than {\"type\": \"text\"}");
        }
    }
    if req.tools.as_ref().is_some_and(|t| !t.is_empty())
        || req
            .tool_choice
            .as_ref()
            .is_some_and(|c| !matches!(c.as_str(), Some("none" | "auto")))
    {
        return refuse("tool calling");
    }
    if req
        .modalities
        .as_ref()
        .is_some_and(|m| m.iter().any(|m| m != "text"))
    {
        return refuse("output modalities other than text");
    }
    Ok(())
}

fn options(req: &ChatRequest) -> Result<OptionsJson, ApiError> {
    let seed = match req.seed {
        Some(s) if s < 0 => {
            return Err(ApiError::unprocessable(format!(
                "seed must be ≥ 0, got {s}"
            )))
        }
        s => s.map(|s| s as u64),
    };
    // Both are checked: `max_completion_tokens` wins, but a 0 in `max_tokens` beside it is still
    // outside the documented range (found by schemathesis).
    for (name, value) in [
        ("max_tokens", req.max_tokens),
        ("max_completion_tokens", req.max_completion_tokens),
    ] {
        if value == Some(0) {
            return Err(ApiError::unprocessable(format!(
                "{name} must be ≥ 1, got 0"
            )));
        }
    }
    Ok(OptionsJson {
        max_new_tokens: req.max_completion_tokens.or(req.max_tokens),
        temperature: req.temperature,
        top_k: req.top_k,
        top_p: req.top_p,
        repetition_penalty: req.repetition_penalty,
        seed,
        ignore_eos: req.ignore_eos,
        constrain_cot: req.constrain_cot,
        ..OptionsJson::default()
    })
}

/// OpenAI messages to a conversation; media decoded and checked. CPU work: run off the async threads.
fn conversation(messages: Vec<ChatMessage>, limits: &Limits) -> Result<Conversation, ApiError> {
    if messages.is_empty() {
        return Err(ApiError::invalid("messages must not be empty"));
    }
    let mut out = Vec::with_capacity(messages.len());
    let mut texts = Vec::new();
    let mut images = 0usize;
    let mut audio_s = 0.0;
    for (i, message) in messages.into_iter().enumerate() {
        let role = match message.role.as_str() {
            "system" | "developer" => "system",
            "user" => "user",
            "assistant" => "assistant",
            other => {
                return Err(ApiError::unprocessable(format!(
                    "messages[{i}].role {other:?} is not supported (system, developer, user, assistant)"
                )))
            }
        };
        let parts = match message.content {
            Some(Value::String(text)) => vec![Part::Text(text)],
            Some(Value::Array(parts)) => parts
                .into_iter()
                .enumerate()
                .map(|(j, part)| {
                    content_part(&format!("messages[{i}].content[{j}]"), role, part, limits)
                })
                .collect::<Result<Vec<_>, _>>()?,
            None | Some(Value::Null) => {
                return Err(ApiError::invalid(format!(
                    "messages[{i}].content is missing"
                )))
            }
            Some(_) => {
                return Err(ApiError::invalid(format!(
                    "messages[{i}].content must be a string or a list of content parts"
                )))
            }
        };
        for part in &parts {
            match part {
                Part::Text(t) => texts.push(t.clone()),
                Part::Image(_) => images += 1,
                Part::Audio(MediaInput::Audio(clip)) => audio_s += audio_duration_s(clip),
                _ => {}
            }
        }
        out.push(Message {
            role: role.to_string(),
            parts,
        });
    }
    if images > limits.max_frames {
        return Err(ApiError::too_large(format!(
            "{images} images exceed the limit of {} (max_frames)",
            limits.max_frames
        )));
    }
    check_total_audio(limits, audio_s)?;
    check_text(limits, texts.iter().map(|t| Some(t.as_str())))?;
    Ok(out)
}

/// The ego state as the driving template writes it (with an empty instruction), as the first part
/// of the last user message: the client's own text follows it.
fn add_ego_context(conversation: &mut Conversation, ego: &EgoState) -> Result<(), ApiError> {
    let context =
        driving_user_text(Some(""), Some(ego)).map_err(|e| ApiError::internal(e.to_string()))?;
    let user = conversation
        .iter_mut()
        .rev()
        .find(|m| m.role == "user")
        .ok_or_else(|| ApiError::unprocessable("`ego` needs a user message to go with"))?;
    user.parts.insert(0, Part::Text(context));
    Ok(())
}

fn content_part(
    field: &str,
    role: &str,
    part: Value,
    limits: &Limits,
) -> Result<Part<MediaInput>, ApiError> {
    let part: ContentPart =
        serde_json::from_value(part).map_err(|e| ApiError::invalid(format!("{field}: {e}")))?;
    if role != "user" && !matches!(part, ContentPart::Text { .. }) {
        return Err(ApiError::unprocessable(format!(
            "{field}: only user messages may carry media"
        )));
    }
    match part {
        ContentPart::Text { text } => Ok(Part::Text(text)),
        ContentPart::ImageUrl { image_url } => {
            let field = format!("{field}.image_url.url");
            // Only data: URLs (the server fetches nothing); their type must be an image's.
            parse_data_url(&field, &image_url.url)?;
            let bytes = decode_base64(&field, &image_url.url, MediaKind::Image)?;
            Ok(Part::Image(MediaInput::Image(check_image(
                &field, bytes, limits,
            )?)))
        }
        ContentPart::InputAudio { input_audio } => {
            let field = format!("{field}.input_audio");
            if !input_audio.format.eq_ignore_ascii_case("wav") {
                return Err(ApiError::unsupported(format!(
                    "{field}.format {:?} is not supported (only \"wav\")",
                    input_audio.format
                )));
            }
            let bytes = decode_base64(
                &format!("{field}.data"),
                &input_audio.data,
                MediaKind::Audio,
            )?;
            Ok(Part::Audio(MediaInput::Audio(decode_audio(
                &field, &bytes, limits,
            )?)))
        }
    }
}

struct ChunkWriter {
    id: String,
    created: u64,
    model: String,
    include_usage: bool,
}

impl ChunkWriter {
    fn chunk(&self, delta: Delta, finish: Option<&'static str>) -> ChatChunk {
        ChatChunk {
            id: self.id.clone(),
            object: "chat.completion.chunk",
            created: self.created,
            model: self.model.clone(),
            choices: vec![ChunkChoice {
                index: 0,
                delta,
                finish_reason: finish,
                logprobs: None,
            }],
            usage: None,
            plan: None,
            timings: None,
        }
    }
}

impl EventWriter for ChunkWriter {
    fn token(&mut self, text: String) -> Event {
        let delta = Delta {
            role: None,
            content: Some(text),
        };
        json_event(None, &self.chunk(delta, None))
    }

    fn done(&mut self, result: Result<Completion, EngineError>) -> Vec<Event> {
        let mut events = Vec::new();
        match result {
            Ok(c) => {
                let mut last = self.chunk(
                    Delta::default(),
                    Some(finish_reason(c.generation.finish_reason)),
                );
                last.plan = Some(c.plan);
                last.timings = Some(c.generation.timings);
                events.push(json_event(None, &last));
                if self.include_usage {
                    let mut usage = self.chunk(Delta::default(), None);
                    usage.choices.clear();
                    usage.usage = Some(c.generation.usage);
                    events.push(json_event(None, &usage));
                }
            }
            Err(e) => events.push(json_event(None, &ApiError::from(e).body())),
        }
        events.push(Event::default().data("[DONE]"));
        events
    }
}
