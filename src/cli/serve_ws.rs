//! `echovla serve`'s `--ws-*` flags: the limits of WebSocket driving sessions (`/v1/stream`).

use clap::{Args, ValueEnum};

use crate::pipeline::session::ClampPolicy;
use crate::server::ws::WsLimits;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ClampArg {
    /// Re-encode audio chunks the whole-clip log-mel floor made stale, re-prefill from the first
    /// (the plan equals the one-shot request's).
    Exact,
    /// Keep them (lower latency; embeddings differ where the floor moved).
    Running,
}

#[derive(Debug, Args)]
pub struct WsArgs {
    /// WebSocket sessions open at once.
    #[arg(long, default_value_t = 8)]
    pub ws_max_sessions: usize,
    /// Largest binary message of a session (camera frame, audio chunk), in bytes.
    #[arg(long, default_value_t = 4 * 1024 * 1024)]
    pub ws_max_message_bytes: usize,
    /// Largest JSON message of a session, in bytes.
    #[arg(long, default_value_t = 64 * 1024)]
    pub ws_max_control_bytes: usize,
    /// Camera frames kept per session.
    #[arg(long, default_value_t = 4)]
    pub ws_max_frames: usize,
    /// Audio of one spoken command, in seconds.
    #[arg(long, default_value_t = 60.0)]
    pub ws_max_audio_s: f64,
    /// A session without messages (and no command) for this long is closed.
    #[arg(long, default_value_t = 300.0)]
    pub ws_idle_timeout_s: f64,
    /// Seconds between the server's pings; a peer silent for two intervals is dropped.
    #[arg(long, default_value_t = 15.0)]
    pub ws_ping_interval_s: f64,
    /// Events queued for a client that does not read before its session is closed.
    #[arg(long, default_value_t = 4096)]
    pub ws_max_queued_events: usize,
    /// What streamed commands do with audio chunks the whole-clip log-mel clamp made stale.
    #[arg(long, value_enum, default_value_t = ClampArg::Exact)]
    pub ws_clamp_policy: ClampArg,
}

impl WsArgs {
    pub fn limits(&self) -> anyhow::Result<WsLimits> {
        let seconds = super::serve::seconds;
        let positive = |flag: &str, n: usize| -> anyhow::Result<usize> {
            if n == 0 {
                anyhow::bail!("{flag} must be at least 1")
            }
            Ok(n)
        };
        if !(self.ws_max_audio_s.is_finite() && self.ws_max_audio_s > 0.0) {
            anyhow::bail!("--ws-max-audio-s must be > 0, got {}", self.ws_max_audio_s);
        }
        Ok(WsLimits {
            max_sessions: positive("--ws-max-sessions", self.ws_max_sessions)?,
            max_message_bytes: positive("--ws-max-message-bytes", self.ws_max_message_bytes)?,
            max_control_bytes: positive("--ws-max-control-bytes", self.ws_max_control_bytes)?,
            max_frames: positive("--ws-max-frames", self.ws_max_frames)?,
            max_audio_s: self.ws_max_audio_s,
            idle_timeout: seconds("--ws-idle-timeout-s", self.ws_idle_timeout_s)?,
            ping_interval: seconds("--ws-ping-interval-s", self.ws_ping_interval_s)?,
            max_queued_events: positive("--ws-max-queued-events", self.ws_max_queued_events)?,
            clamp_policy: match self.ws_clamp_policy {
                ClampArg::Exact => ClampPolicy::Exact,
                ClampArg::Running => ClampPolicy::Running,
            },
        })
    }
}
