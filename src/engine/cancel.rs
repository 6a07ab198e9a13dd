//! Why a job stopped early, and the token that carries it from a front end (or the engine) to the
//! worker, which checks it between tokens.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;

/// Why a job was stopped before it finished. Doubles as the `reason` label of the cancellation metric.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CancelReason {
    /// The client went away (its receiver was dropped: connection closed).
    ClientGone,
    /// The caller asked for it (a session's newer command, an explicit cancel).
    Requested,
    /// The request's deadline passed.
    Deadline,
    /// The server is shutting down and the drain deadline passed.
    Shutdown,
}

impl CancelReason {
    pub const ALL: [CancelReason; 4] = [
        CancelReason::ClientGone,
        CancelReason::Requested,
        CancelReason::Deadline,
        CancelReason::Shutdown,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            CancelReason::ClientGone => "client_gone",
            CancelReason::Requested => "requested",
            CancelReason::Deadline => "deadline",
            CancelReason::Shutdown => "shutdown",
        }
    }

    fn code(self) -> u8 {
        match self {
            CancelReason::ClientGone => 1,
            CancelReason::Requested => 2,
            CancelReason::Deadline => 3,
            CancelReason::Shutdown => 4,
        }
    }

    fn from_code(code: u8) -> Option<Self> {
        CancelReason::ALL.into_iter().find(|r| r.code() == code)
    }
}

impl std::fmt::Display for CancelReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A shared flag; the first reason set wins.
#[derive(Debug, Clone, Default)]
pub struct CancelToken(Arc<AtomicU8>);

impl CancelToken {
    pub fn new() -> Self {
        Self::default()
    }

    /// Requests cancellation; a reason already set is kept.
    pub fn cancel(&self, reason: CancelReason) {
        let _ = self
            .0
            .compare_exchange(0, reason.code(), Ordering::AcqRel, Ordering::Acquire);
    }

    pub fn reason(&self) -> Option<CancelReason> {
        CancelReason::from_code(self.0.load(Ordering::Acquire))
    }

    pub fn is_cancelled(&self) -> bool {
        self.reason().is_some()
    }

    /// Whether both are handles of one token.
    pub fn same_as(&self, other: &CancelToken) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_reason_wins() {
        let token = CancelToken::new();
        assert_eq!(token.reason(), None);
        let other = token.clone();
        other.cancel(CancelReason::Deadline);
        token.cancel(CancelReason::Shutdown);
        assert_eq!(token.reason(), Some(CancelReason::Deadline));
        assert!(other.is_cancelled());
    }

    #[test]
    fn codes_round_trip() {
        for r in CancelReason::ALL {
            assert_eq!(CancelReason::from_code(r.code()), Some(r));
        }
        assert_eq!(CancelReason::from_code(0), None);
    }
}
