//! What a WebSocket session may do; all configurable from `echovla serve`'s `--ws-*` flags.

use std::time::Duration;

use crate::pipeline::session::ClampPolicy;

#[derive(Debug, Clone, PartialEq)]
pub struct WsLimits {
    /// Sessions open at once; one more is answered `too_many_sessions` and closed (1013).
    pub max_sessions: usize,
    /// Largest binary message (a camera frame, an audio chunk): larger ones get `message_too_large`
    /// and are dropped. Messages beyond [`WsLimits::transport_max_bytes`] close the session (1009).
    pub max_message_bytes: usize,
    /// Largest text (JSON) message.
    pub max_control_bytes: usize,
    /// Camera frames kept per session (the latest is used for the next command).
    pub max_frames: usize,
    /// Audio of one command, in seconds.
    pub max_audio_s: f64,
    /// A session with no client message (and no command running) for this long is closed (1001).
    pub idle_timeout: Duration,
    /// The server pings this often; a peer silent for two intervals (no pong) is gone.
    pub ping_interval: Duration,
    /// Events queued for a client that does not read them before the session is closed (1008).
    pub max_queued_events: usize,
    /// What a command does with audio chunks the whole-clip log-mel clamp made stale.
    pub clamp_policy: ClampPolicy,
}

impl Default for WsLimits {
    fn default() -> Self {
        Self {
            max_sessions: 8,
            max_message_bytes: 4 * 1024 * 1024,
            max_control_bytes: 64 * 1024,
            max_frames: 4,
            max_audio_s: 60.0,
            idle_timeout: Duration::from_secs(300),
            ping_interval: Duration::from_secs(15),
            max_queued_events: 4096,
            clamp_policy: ClampPolicy::Exact,
        }
    }
}

impl WsLimits {
    /// The transport's own cap: a message this large is not even buffered.
    pub fn transport_max_bytes(&self) -> usize {
        self.max_message_bytes
            .max(self.max_control_bytes)
            .saturating_mul(4)
    }
}
