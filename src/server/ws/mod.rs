//! `GET /v1/stream`: WebSocket driving sessions (issue 7; protocol in `proto/ws.md`, messages in
//! `proto/ws/*.schema.json`).
//!
//! A session keeps the latest camera frames and has at most one command at a time: its audio is
//! decoded as it arrives (`audio_in`) and handed to the model in steps (`steps`) that run on the
//! engine's worker thread, where `pipeline::session` prefills the prompt incrementally. `connection`
//! is the state machine between the socket and those steps; `protocol` the message types; `limits`
//! what a session may do.

mod audio_in;
mod connection;
pub mod limits;
pub mod protocol;
mod steps;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use axum::extract::{State, WebSocketUpgrade};
use axum::response::Response;

pub use connection::close;
pub use limits::WsLimits;

use super::AppState;

/// The WebSocket route's share of the server: its limits and the count of open sessions.
#[derive(Clone)]
pub struct WsState {
    pub limits: Arc<WsLimits>,
    open: Arc<AtomicUsize>,
}

impl WsState {
    pub fn new(limits: WsLimits) -> Self {
        Self {
            limits: Arc::new(limits),
            open: Arc::new(AtomicUsize::new(0)),
        }
    }

    /// Sessions open now.
    pub fn open_sessions(&self) -> usize {
        self.open.load(Ordering::Relaxed)
    }

    /// A place for one more session, if the limit allows.
    fn acquire(&self) -> Option<SessionSlot> {
        let max = self.limits.max_sessions;
        self.open
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                (n < max).then_some(n + 1)
            })
            .ok()
            .map(|_| SessionSlot(self.open.clone()))
    }
}

/// Counts one open session until dropped.
pub(crate) struct SessionSlot(Arc<AtomicUsize>);

impl Drop for SessionSlot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Upgrades to a session (or to a refusal when the server has its fill of sessions).
pub async fn handle(State(app): State<AppState>, upgrade: WebSocketUpgrade) -> Response {
    let cap = app.ws.limits.transport_max_bytes();
    let slot = app.ws.acquire();
    upgrade
        .protocols([super::auth::SUBPROTOCOL])
        .max_message_size(cap)
        .max_frame_size(cap)
        .on_upgrade(move |socket| connection::run(socket, app, slot))
}
