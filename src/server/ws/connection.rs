//! One WebSocket session: the client's messages and the model steps' events in one loop, which keeps
//! the session's state machine — the latest frames, the command being spoken (or generated), the
//! steps waiting for the model — and answers with typed events.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::ws::{CloseFrame, Message, WebSocket};
use futures::{SinkExt, StreamExt};
use tokio::sync::mpsc;
use tracing::Instrument;

use super::audio_in::AudioStream;
use super::limits::WsLimits;
use super::protocol::{
    self, AudioFormat, ClientMessage, ErrorCode, Latency, LimitsView, PlanEvent, ServerEvent,
    WsError,
};
use super::steps::{Step, StepEvent, Steps};
use super::SessionSlot;
use crate::audio::wav::{AudioError, AudioLimits};
use crate::engine::{CancelReason, EngineError, EngineState};
use crate::pipeline::session::{
    CommandSpec, DrivingSession, PrefixSpec, SessionConfig, SessionFrame, SessionStep, StepReport,
};
use crate::server::error::ApiError;
use crate::server::media::check_image;
use crate::server::validation::{check_options, check_text, OptionsJson};
use crate::server::AppState;

/// Close codes (RFC 6455 §7.4.1).
pub mod close {
    pub const NORMAL: u16 = 1000;
    pub const GOING_AWAY: u16 = 1001;
    pub const POLICY: u16 = 1008;
    pub const TOO_BIG: u16 = 1009;
    pub const INTERNAL: u16 = 1011;
    pub const TRY_LATER: u16 = 1013;
}

/// How often the loop looks at the clock (idle timeout, keep-alive, draining).
const TICK: Duration = Duration::from_millis(250);
/// How long the writer may take to flush the last events after the session ended.
const FLUSH_TIMEOUT: Duration = Duration::from_secs(5);

/// Serves one upgraded connection until either side closes it.
pub async fn run(socket: WebSocket, app: AppState, slot: Option<SessionSlot>) {
    let session_id = uuid::Uuid::new_v4().to_string();
    let span = tracing::info_span!("ws_session", session_id = %session_id);
    serve_connection(socket, app, slot, session_id)
        .instrument(span)
        .await
}

async fn serve_connection(
    socket: WebSocket,
    app: AppState,
    slot: Option<SessionSlot>,
    session_id: String,
) {
    let limits = app.ws.limits.clone();
    let (sink, mut stream) = socket.split();
    let (out, rx) = mpsc::channel(limits.max_queued_events.max(8));
    let writer = tokio::spawn(write(sink, rx));
    let mut conn = Connection::new(app, limits, out, session_id);
    match slot {
        Some(_) => {
            tracing::info!("session opened");
            conn.serve(&mut stream).await;
        }
        None => conn.refuse(),
    }
    tracing::info!("session closed");
    let slow = conn.slow_client;
    drop(conn);
    if slow {
        writer.abort();
    } else if tokio::time::timeout(FLUSH_TIMEOUT, writer).await.is_err() {
        tracing::info!("the client did not take the last events; dropped");
    }
}

async fn write(
    mut sink: futures::stream::SplitSink<WebSocket, Message>,
    mut rx: mpsc::Receiver<Message>,
) {
    while let Some(message) = rx.recv().await {
        let last = matches!(message, Message::Close(_));
        if sink.send(message).await.is_err() || last {
            break;
        }
    }
    let _ = sink.close().await;
}

/// The command between `command_start` and its plan (or cancellation, or error).
struct Command {
    id: String,
    audio: AudioStream,
    /// The rate a WAV header must have (`sample_rate` of `command_start`).
    declared_rate_hz: Option<u32>,
    prefix: PrefixSpec,
    spec: Option<CommandSpec>,
    timeout: Duration,
    ended_at: Option<Instant>,
    first_token_at: Option<Instant>,
}

struct Connection {
    app: AppState,
    limits: Arc<WsLimits>,
    out: mpsc::Sender<Message>,
    session_id: String,
    steps: Steps,
    frames: VecDeque<SessionFrame>,
    next_frame_seq: u64,
    /// A `frame` message announced the next binary message.
    frame_announced: bool,
    command: Option<Command>,
    /// A command that failed while its audio was still arriving: the rest of it is ignored.
    failed: Option<String>,
    /// System prompt and pixel bounds of the last command, for prefixes prefilled ahead of the next.
    defaults: PrefixSpec,
    /// The frame of the last prefix handed to the model.
    prefix_frame: Option<u64>,
    last_message_at: Instant,
    last_heard_at: Instant,
    last_ping_at: Instant,
    closing: Option<(u16, &'static str)>,
    slow_client: bool,
}

impl Connection {
    fn new(
        app: AppState,
        limits: Arc<WsLimits>,
        out: mpsc::Sender<Message>,
        session_id: String,
    ) -> Self {
        let session = DrivingSession::new(SessionConfig {
            clamp_policy: limits.clamp_policy,
        });
        let steps = Steps::new(session, app.engine.clone(), session_id.clone());
        let now = Instant::now();
        Self {
            app,
            limits,
            out,
            session_id,
            steps,
            frames: VecDeque::new(),
            next_frame_seq: 1,
            frame_announced: false,
            command: None,
            failed: None,
            defaults: PrefixSpec::default(),
            prefix_frame: None,
            last_message_at: now,
            last_heard_at: now,
            last_ping_at: now,
            closing: None,
            slow_client: false,
        }
    }

    /// Answers a session over the limit, then closes.
    fn refuse(&mut self) {
        let message = format!(
            "{} sessions are open, the most this server allows",
            self.limits.max_sessions
        );
        self.send(WsError::new(ErrorCode::TooManySessions, message).event(None));
        self.close(close::TRY_LATER, "too many sessions");
    }

    async fn serve(&mut self, stream: &mut futures::stream::SplitStream<WebSocket>) {
        if let Err(e) = self.check_ready() {
            self.send(e.event(None));
            self.close(close::TRY_LATER, "model not ready");
            return;
        }
        let hello = ServerEvent::Session {
            session_id: self.session_id.clone(),
            model: self.app.model_name(),
            limits: LimitsView {
                max_message_bytes: self.limits.max_message_bytes,
                max_control_bytes: self.limits.max_control_bytes,
                max_audio_s: self.limits.max_audio_s,
                max_frames: self.limits.max_frames,
                idle_timeout_s: self.limits.idle_timeout.as_secs_f64(),
            },
        };
        self.send(hello);
        let mut ticker = tokio::time::interval(TICK);
        ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        while self.closing.is_none() {
            while let Some(event) = self.steps.pump() {
                self.on_step(event);
            }
            if self.closing.is_some() {
                break;
            }
            let retry = self.steps.retry_at();
            tokio::select! {
                message = stream.next() => match message {
                    Some(Ok(message)) => self.on_message(message),
                    Some(Err(e)) => self.on_transport_error(e),
                    None => break,
                },
                event = self.steps.next() => self.on_step(event),
                _ = ticker.tick() => self.on_tick(),
                _ = sleep_until(retry), if retry.is_some() => {}
            }
        }
    }

    fn check_ready(&self) -> Result<(), WsError> {
        let e = match self.app.engine.state() {
            EngineState::Ready => return Ok(()),
            EngineState::Loading => EngineError::Loading,
            EngineState::Failed(m) => EngineError::LoadFailed(m),
            EngineState::Draining => EngineError::ShuttingDown,
        };
        Err(ApiError::from(e).into())
    }

    // ---- client messages ----

    fn on_message(&mut self, message: Message) {
        self.last_heard_at = Instant::now();
        match message {
            Message::Text(text) => {
                self.last_message_at = Instant::now();
                if text.len() > self.limits.max_control_bytes {
                    let e = WsError::new(
                        ErrorCode::MessageTooLarge,
                        format!(
                            "a text message of {} bytes exceeds the limit of {}",
                            text.len(),
                            self.limits.max_control_bytes
                        ),
                    );
                    return self.send(e.event(None));
                }
                match protocol::parse(text.as_str()) {
                    Ok(message) => self.on_client(message),
                    Err(e) => self.send(e.event(None)),
                }
            }
            Message::Binary(bytes) => {
                self.last_message_at = Instant::now();
                self.on_binary(&bytes);
            }
            Message::Close(_) => self.closing = Some((close::NORMAL, "")),
            // Pongs (and pings, which the transport answers) only show the peer is alive.
            Message::Ping(_) | Message::Pong(_) => {}
        }
    }

    fn on_transport_error(&mut self, e: axum::Error) {
        // The transport cannot go on reading after this; the most likely cause is a message over its
        // size cap (tungstenite's "Space limit exceeded: Message too long").
        let text = e.to_string();
        tracing::info!(error = %text, "transport error");
        let (code, close_code) = if text.contains("too long") || text.contains("limit") {
            (ErrorCode::MessageTooLarge, close::TOO_BIG)
        } else {
            (ErrorCode::InvalidMessage, close::POLICY)
        };
        self.send(
            WsError::new(code, format!("the connection cannot continue: {text}")).event(None),
        );
        self.close(close_code, "transport error");
    }

    fn on_client(&mut self, message: ClientMessage) {
        match message {
            ClientMessage::Frame { timestamp } => {
                if !timestamp.is_finite() {
                    let e = WsError::new(
                        ErrorCode::InvalidMessage,
                        "`timestamp` must be a finite number",
                    );
                    return self.send(e.event(None));
                }
                if self.frame_announced {
                    let e = WsError::new(
                        ErrorCode::InvalidMessage,
                        "a `frame` message while the previous one still waits for its image",
                    );
                    self.send(e.event(None));
                }
                self.frame_announced = true;
            }
            ClientMessage::CommandStart {
                id,
                audio_format,
                sample_rate,
                channels,
                prompt,
                system,
                options,
            } => {
                let start = CommandStart {
                    id,
                    audio_format,
                    sample_rate,
                    channels,
                    prompt,
                    system,
                    options,
                };
                if let Err((id, e)) = self.command_start(start) {
                    self.send(e.event(id));
                }
            }
            ClientMessage::CommandEnd { id } => self.command_end(id),
            ClientMessage::Cancel { id } => self.cancel(id),
            ClientMessage::Ping => self.send(ServerEvent::Pong),
        }
    }

    fn on_binary(&mut self, bytes: &[u8]) {
        let announced = std::mem::take(&mut self.frame_announced);
        if bytes.len() > self.limits.max_message_bytes {
            let e = WsError::new(
                ErrorCode::MessageTooLarge,
                format!(
                    "a binary message of {} bytes exceeds the limit of {}",
                    bytes.len(),
                    self.limits.max_message_bytes
                ),
            );
            return match (announced, self.receiving_id()) {
                (false, Some(id)) => self.fail_command(id, e),
                _ => self.send(e.event(None)),
            };
        }
        if announced {
            return self.on_frame(bytes);
        }
        match self.receiving_id() {
            Some(id) => {
                if let Err(e) = self.on_audio(bytes) {
                    self.fail_command(id, e);
                }
            }
            // The rest of a command that already failed.
            None if self.failed.is_some() => {}
            None => {
                let e = WsError::new(
                    ErrorCode::UnexpectedBinary,
                    "a binary message must follow a `frame` message or belong to a command between \
                     `command_start` and `command_end`",
                );
                self.send(e.event(None));
            }
        }
    }

    fn on_frame(&mut self, bytes: &[u8]) {
        let origin = format!("frame {}", self.next_frame_seq);
        let image = match check_image(&origin, bytes.to_vec(), &self.app.limits) {
            Ok(image) => image,
            Err(e) => return self.send(WsError::from(e).event(None)),
        };
        self.frames.push_back(SessionFrame {
            seq: self.next_frame_seq,
            image: Arc::new(image),
        });
        self.next_frame_seq += 1;
        while self.frames.len() > self.limits.max_frames.max(1) {
            self.frames.pop_front();
        }
        // While a command runs its frame stays; the new one serves the next command.
        if self.command.is_none() {
            self.prefill_latest_frame();
        }
    }

    fn command_start(&mut self, start: CommandStart) -> Result<(), (Option<String>, WsError)> {
        let id = start.id.clone();
        let invalid = |e: WsError| (Some(id.clone()), e);
        if id.is_empty() || id.len() > 128 {
            return Err(invalid(WsError::new(
                ErrorCode::InvalidMessage,
                "`id` must have 1 to 128 characters",
            )));
        }
        self.check_ready().map_err(invalid)?;
        let checked =
            check_options(&start.options, &self.app.limits).map_err(|e| invalid(e.into()))?;
        check_command_text(&start, &self.app.limits).map_err(invalid)?;
        let audio_limits = AudioLimits {
            max_duration_s: self.limits.max_audio_s,
            ..AudioLimits::default()
        };
        let audio = AudioStream::new(
            start.audio_format,
            start.sample_rate,
            start.channels,
            audio_limits,
            &format!("command {id} audio"),
        )
        .map_err(|e| invalid(audio_error(e)))?;
        if let Some(old) = self.command.take() {
            self.steps.drop_command(&old.id);
            self.send(ServerEvent::Cancelled { id: old.id });
        }
        self.failed = None;
        let options = checked.options;
        self.defaults = PrefixSpec {
            frame: None,
            system: start.system.clone(),
            min_pixels: options.min_pixels,
            max_pixels: options.max_pixels,
        };
        let prefix = PrefixSpec {
            frame: self.frames.back().cloned(),
            ..self.defaults.clone()
        };
        let timeout = checked.deadline.saturating_duration_since(Instant::now());
        let spec = CommandSpec {
            input_rate_hz: 0,
            prompt: start.prompt,
            options,
        };
        let mut command = Command {
            id: id.clone(),
            audio,
            declared_rate_hz: start.sample_rate,
            prefix,
            spec: Some(spec),
            timeout,
            ended_at: None,
            first_token_at: None,
        };
        self.prefix_frame = command.prefix.frame.as_ref().map(|f| f.seq);
        self.send(ServerEvent::Accepted { id: id.clone() });
        if command.audio.sample_rate_hz().is_none() {
            // A WAV stream: prefill the prefix now, open the command once its header tells the rate.
            self.steps.push(Step {
                step: SessionStep::Prefix(command.prefix.clone()),
                command: Some(id.clone()),
                deadline: None,
            });
        } else {
            self.open_command(&mut command).map_err(invalid)?;
        }
        self.command = Some(command);
        Ok(())
    }

    /// Queues the model's `Start` once the input rate is known.
    fn open_command(&mut self, command: &mut Command) -> Result<(), WsError> {
        let (Some(rate), Some(mut spec)) = (command.audio.sample_rate_hz(), command.spec.take())
        else {
            return Ok(());
        };
        if let Some(declared) = command.declared_rate_hz {
            if declared != rate {
                return Err(WsError::new(
                    ErrorCode::Unprocessable,
                    format!("the WAV header says {rate} Hz, `command_start` said {declared} Hz"),
                ));
            }
        }
        spec.input_rate_hz = rate;
        self.steps.push(Step {
            step: SessionStep::Start {
                prefix: command.prefix.clone(),
                command: spec,
            },
            command: Some(command.id.clone()),
            deadline: None,
        });
        Ok(())
    }

    fn on_audio(&mut self, bytes: &[u8]) -> Result<(), WsError> {
        let Some(mut command) = self.command.take() else {
            return Ok(());
        };
        let result = command
            .audio
            .push(bytes)
            .map_err(audio_error)
            .and_then(|samples| {
                self.open_command(&mut command)?;
                if !samples.is_empty() {
                    self.steps.push(Step {
                        step: SessionStep::Audio(samples),
                        command: Some(command.id.clone()),
                        deadline: None,
                    });
                }
                Ok(())
            });
        self.command = Some(command);
        result
    }

    fn command_end(&mut self, id: String) {
        if self.failed.as_deref() == Some(id.as_str()) {
            self.failed = None;
            return;
        }
        if self.receiving_id().as_deref() != Some(id.as_str()) {
            let e = WsError::new(
                ErrorCode::UnknownCommand,
                format!("no command {id:?} is receiving audio"),
            );
            return self.send(e.event(Some(id)));
        }
        let finished = self
            .command
            .as_ref()
            .map(|c| c.audio.finish().map_err(audio_error));
        if let Some(Err(e)) = finished {
            self.fail_command(id, e);
            self.failed = None;
            return;
        }
        if let Some(command) = self.command.as_mut() {
            let now = Instant::now();
            command.ended_at = Some(now);
            self.steps.push(Step {
                step: SessionStep::End,
                command: Some(id),
                deadline: Some(now + command.timeout),
            });
        }
    }

    fn cancel(&mut self, id: String) {
        match self.command.as_ref() {
            Some(c) if c.id == id => {
                self.steps.drop_command(&id);
                self.steps.push(Step {
                    step: SessionStep::Cancel,
                    command: None,
                    deadline: None,
                });
                self.command = None;
                self.send(ServerEvent::Cancelled { id });
                self.after_command();
            }
            _ => {
                let e = WsError::new(
                    ErrorCode::UnknownCommand,
                    format!("no command {id:?} is open"),
                );
                self.send(e.event(Some(id)));
            }
        }
    }

    /// The open command's id while its audio is still arriving.
    fn receiving_id(&self) -> Option<String> {
        self.command
            .as_ref()
            .filter(|c| c.ended_at.is_none())
            .map(|c| c.id.clone())
    }

    /// Answers `error` for the open command `id` and forgets it.
    fn fail_command(&mut self, id: String, e: WsError) {
        if self.command.as_ref().is_some_and(|c| c.id == id) {
            let receiving = self.receiving_id().is_some();
            self.command = None;
            self.steps.drop_command(&id);
            if receiving {
                self.failed = Some(id.clone());
            }
            self.send(e.event(Some(id)));
            self.after_command();
        }
    }

    /// After a command: a frame that arrived meanwhile is prefilled for the next one.
    fn after_command(&mut self) {
        if let Some(code) = self.closing_after_command() {
            return self.close(code, "server shutting down");
        }
        let latest = self.frames.back().map(|f| f.seq);
        if latest.is_some() && latest != self.prefix_frame {
            self.prefill_latest_frame();
        }
    }

    fn prefill_latest_frame(&mut self) {
        let prefix = PrefixSpec {
            frame: self.frames.back().cloned(),
            ..self.defaults.clone()
        };
        self.prefix_frame = prefix.frame.as_ref().map(|f| f.seq);
        self.steps.push(Step {
            step: SessionStep::Prefix(prefix),
            command: None,
            deadline: None,
        });
    }

    // ---- model steps ----

    fn on_step(&mut self, event: StepEvent) {
        match event {
            StepEvent::Token { command, text } => {
                let Some(c) = self.command.as_mut() else {
                    return;
                };
                if command.as_deref() != Some(c.id.as_str()) {
                    return;
                }
                c.first_token_at.get_or_insert_with(Instant::now);
                let id = c.id.clone();
                self.send(ServerEvent::Token { id, text });
            }
            StepEvent::Done { step, result } => self.on_step_done(step, result),
        }
    }

    fn on_step_done(&mut self, step: Step, result: Result<StepReport, EngineError>) {
        let current = self.command.as_ref().map(|c| c.id.clone());
        let mine = step.command.is_some() && step.command == current;
        match result {
            Ok(StepReport::Planned(plan)) if mine => {
                let Some(command) = self.command.take() else {
                    return;
                };
                let ended = command.ended_at.unwrap_or_else(Instant::now);
                let latency = Latency {
                    command_end_to_first_token_ms: command
                        .first_token_at
                        .map(|t| (t - ended).as_secs_f64() * 1e3),
                    command_end_to_plan_ms: ended.elapsed().as_secs_f64() * 1e3,
                };
                let generation = plan.output.generation;
                let event = PlanEvent {
                    id: command.id,
                    model: self.app.model_name(),
                    text: generation.text,
                    plan: plan.output.plan,
                    finish_reason: generation.finish_reason,
                    usage: generation.usage,
                    timings: generation.timings,
                    latency,
                    session: plan.session,
                };
                self.send(ServerEvent::Plan(Box::new(event)));
                self.after_command();
            }
            Ok(_) => {}
            // Our own cancellation (a newer command, `cancel`): already answered.
            Err(EngineError::Cancelled(CancelReason::Requested)) if !mine => {}
            Err(e) => {
                let shutting_down = matches!(
                    e,
                    EngineError::ShuttingDown | EngineError::Cancelled(CancelReason::Shutdown)
                );
                let e = WsError::from(ApiError::from(e));
                match step.command {
                    Some(id) if mine => self.fail_command(id, e),
                    Some(_) => {}
                    None => {
                        // A frame's prefix failed: that frame cannot serve a command.
                        if let SessionStep::Prefix(spec) = &step.step {
                            let bad = spec.frame.as_ref().map(|f| f.seq);
                            self.frames.retain(|f| Some(f.seq) != bad);
                            if self.prefix_frame == bad {
                                self.prefix_frame = None;
                            }
                        }
                        self.send(e.event(None));
                    }
                }
                if shutting_down {
                    self.close(close::GOING_AWAY, "server shutting down");
                }
            }
        }
    }

    // ---- time ----

    fn on_tick(&mut self) {
        let now = Instant::now();
        if self.app.engine.state() == EngineState::Draining {
            if let Some(code) = self.closing_after_command() {
                let e = WsError::new(ErrorCode::ShuttingDown, "the server is shutting down");
                self.send(e.event(None));
                return self.close(code, "server shutting down");
            }
        }
        if now - self.last_heard_at > 2 * self.limits.ping_interval {
            tracing::info!("no pong for two ping intervals; the peer is gone");
            self.closing = Some((close::GOING_AWAY, "no pong"));
            return;
        }
        if self.command.is_none()
            && !self.steps.is_busy()
            && now - self.last_message_at > self.limits.idle_timeout
        {
            let e = WsError::new(
                ErrorCode::IdleTimeout,
                format!(
                    "no message for {:.0} s",
                    self.limits.idle_timeout.as_secs_f64()
                ),
            );
            self.send(e.event(None));
            return self.close(close::GOING_AWAY, "idle timeout");
        }
        if now - self.last_ping_at >= self.limits.ping_interval {
            self.last_ping_at = now;
            self.push(Message::Ping(Vec::new().into()));
        }
    }

    /// While draining: the close code once no command is generating (`None` while one is).
    fn closing_after_command(&self) -> Option<u16> {
        if self.app.engine.state() != EngineState::Draining {
            return None;
        }
        let generating = self.command.as_ref().is_some_and(|c| c.ended_at.is_some());
        (!generating).then_some(close::GOING_AWAY)
    }

    // ---- output ----

    fn send(&mut self, event: ServerEvent) {
        let text = serde_json::to_string(&event).unwrap_or_else(|e| {
            format!("{{\"type\":\"error\",\"code\":\"internal_error\",\"message\":\"cannot serialise an event: {e}\"}}")
        });
        self.push(Message::Text(text.into()));
    }

    fn push(&mut self, message: Message) {
        if self.slow_client {
            return;
        }
        if let Err(mpsc::error::TrySendError::Full(_)) = self.out.try_send(message) {
            tracing::info!("the client does not read its events; closing");
            self.slow_client = true;
            self.closing = Some((close::POLICY, "slow client"));
        }
    }

    fn close(&mut self, code: u16, reason: &'static str) {
        if self.closing.is_some() {
            return;
        }
        self.push(Message::Close(Some(CloseFrame {
            code,
            reason: reason.into(),
        })));
        self.closing = Some((code, reason));
    }
}

struct CommandStart {
    id: String,
    audio_format: AudioFormat,
    sample_rate: Option<u32>,
    channels: Option<u16>,
    prompt: Option<String>,
    system: Option<String>,
    options: OptionsJson,
}

fn check_command_text(start: &CommandStart, limits: &crate::server::Limits) -> Result<(), WsError> {
    check_text(limits, [start.prompt.as_deref(), start.system.as_deref()])?;
    if start.prompt.as_deref().is_some_and(|p| p.trim().is_empty()) {
        return Err(WsError::new(ErrorCode::Unprocessable, "prompt is empty"));
    }
    if start.options.fps.is_some() {
        return Err(WsError::new(
            ErrorCode::Unprocessable,
            "options.fps applies to frame sequences, which sessions do not send",
        ));
    }
    Ok(())
}

fn audio_error(e: AudioError) -> WsError {
    let code = match &e {
        AudioError::TooLong { .. } => ErrorCode::AudioTooLong,
        AudioError::UnsupportedFormat { .. } => ErrorCode::UnsupportedMediaType,
        _ => ErrorCode::Unprocessable,
    };
    WsError::new(code, e.to_string())
}

async fn sleep_until(at: Option<Instant>) {
    match at {
        Some(at) => tokio::time::sleep_until(at.into()).await,
        None => std::future::pending().await,
    }
}
