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

use super::limits::WsLimits;
use super::protocol::{
    self, ClientMessage, ErrorCode, Latency, LimitsView, PlanEvent, ServerEvent, WsError,
};
use super::steps::{Step, StepEvent, Steps};
use super::SessionSlot;
use crate::engine::{CancelReason, EngineError, EngineState};
use crate::pipeline::session::{
    DrivingSession, PrefixSpec, SessionConfig, SessionFrame, SessionStep, StepReport,
};
use crate::plan::ego::EgoState;
use crate::server::error::ApiError;
use crate::server::media::check_image;
use crate::server::validation::check_ego;
use crate::server::AppState;

mod command;

use command::Command;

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
    /// The announced frame's timestamp and ego state.
    announced_meta: (f64, Option<EgoState>),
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
            announced_meta: (0.0, None),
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
        let (code, close_code) = if is_capacity_error(&e) {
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
            ClientMessage::Frame { timestamp, ego } => {
                if !timestamp.is_finite() {
                    let e = WsError::new(
                        ErrorCode::InvalidMessage,
                        "`timestamp` must be a finite number",
                    );
                    return self.send(e.event(None));
                }
                // Refused like a bad timestamp: the frame is not announced.
                let ego = match check_ego(ego) {
                    Ok(ego) => ego,
                    Err(e) => return self.send(WsError::from(e).event(None)),
                };
                self.announced_meta = (timestamp, ego);
                if self.frame_announced {
                    let e = WsError::new(
                        ErrorCode::InvalidMessage,
                        "a `frame` message while the previous one still waits for its image",
                    );
                    self.send(e.event(None));
                }
                self.frame_announced = true;
            }
            ClientMessage::CommandStart(start) => {
                if let Err((id, e)) = self.command_start(start) {
                    self.send(e.event(id));
                }
            }
            ClientMessage::CommandEnd { id, timestamp } => self.command_end(id, timestamp),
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
        let (timestamp_s, ego) = std::mem::take(&mut self.announced_meta);
        self.frames.push_back(SessionFrame {
            timestamp_s,
            ego,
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
                let mut plan_out = plan.output.plan;
                if let Some(timing) = plan_out.timing.as_mut() {
                    timing.speech_end_timestamp_s = command.speech_end_timestamp_s;
                }
                let event = PlanEvent {
                    id: command.id,
                    model: self.app.model_name(),
                    text: generation.text,
                    plan: plan_out,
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

async fn sleep_until(at: Option<Instant>) {
    match at {
        Some(at) => tokio::time::sleep_until(at.into()).await,
        None => std::future::pending().await,
    }
}

/// Whether a transport error is tungstenite's size cap (a message or frame over
/// `max_message_size`), found by its type in the error's source chain, not by its text.
fn is_capacity_error(e: &axum::Error) -> bool {
    let mut source: Option<&(dyn std::error::Error + 'static)> = std::error::Error::source(e);
    while let Some(s) = source {
        if let Some(tungstenite::Error::Capacity(_)) = s.downcast_ref::<tungstenite::Error>() {
            return true;
        }
        source = s.source();
    }
    false
}

#[cfg(test)]
mod tests {
    use super::is_capacity_error;

    /// Issue 13: transport errors used to be classified by searching their text for "too long" /
    /// "limit", so any error saying so was answered `message_too_large`.
    #[test]
    fn only_the_size_cap_found_by_type_is_message_too_large() {
        let cap = tungstenite::Error::Capacity(tungstenite::error::CapacityError::MessageTooLong {
            size: 10,
            max_size: 5,
        });
        assert!(is_capacity_error(&axum::Error::new(cap)));
        for text in [
            "rate limit reached",
            "header line too long",
            "Message too long",
        ] {
            let io = tungstenite::Error::Io(std::io::Error::other(text));
            assert!(!is_capacity_error(&axum::Error::new(io)), "{text}");
            let plain = std::io::Error::other(text);
            assert!(!is_capacity_error(&axum::Error::new(plain)), "{text}");
        }
    }
}
