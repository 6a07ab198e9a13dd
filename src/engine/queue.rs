//! The bounded admission queue between the async front ends and the model worker thread.
//!
//! A full queue refuses at once (the caller answers 429) instead of making clients wait unboundedly;
//! the worker blocks on a condition variable. `pop_batch` is the seam for batching: today the worker
//! takes one job at a time. The depth gauge is updated under the lock, so it never shows a stale value.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};

use metrics::Gauge;

struct State<T> {
    items: VecDeque<T>,
    closed: bool,
}

pub(crate) struct AdmissionQueue<T> {
    state: Mutex<State<T>>,
    ready: Condvar,
    capacity: usize,
    depth: Gauge,
}

/// Why a push was refused; the item comes back to the caller.
#[derive(Debug)]
pub(crate) enum PushError<T> {
    Full(T),
    Closed(T),
}

impl<T> AdmissionQueue<T> {
    pub fn new(capacity: usize, depth: Gauge) -> Self {
        Self {
            state: Mutex::new(State {
                items: VecDeque::new(),
                closed: false,
            }),
            ready: Condvar::new(),
            capacity,
            depth,
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    fn lock(&self) -> MutexGuard<'_, State<T>> {
        // A panic while holding this lock cannot leave the deque inconsistent (no user code runs
        // under it), so a poisoned lock is still safe to use.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Adds an item unless the queue is full or closed; returns the new depth.
    pub fn try_push(&self, item: T) -> Result<usize, PushError<T>> {
        let mut state = self.lock();
        if state.closed {
            return Err(PushError::Closed(item));
        }
        if state.items.len() >= self.capacity {
            return Err(PushError::Full(item));
        }
        state.items.push_back(item);
        let depth = state.items.len();
        self.depth.set(depth as f64);
        drop(state);
        self.ready.notify_one();
        Ok(depth)
    }

    /// Up to `max` items, waiting while the queue is empty; `None` once closed and empty.
    pub fn pop_batch(&self, max: usize) -> Option<Vec<T>> {
        let mut state = self.lock();
        loop {
            if !state.items.is_empty() {
                let n = max.max(1).min(state.items.len());
                let batch = state.items.drain(..n).collect();
                self.depth.set(state.items.len() as f64);
                return Some(batch);
            }
            if state.closed {
                return None;
            }
            state = self.ready.wait(state).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Up to `max` items waiting now, without blocking (none when empty).
    pub fn try_pop_batch(&self, max: usize) -> Vec<T> {
        let mut state = self.lock();
        let n = max.min(state.items.len());
        let batch = state.items.drain(..n).collect();
        self.depth.set(state.items.len() as f64);
        batch
    }

    pub fn len(&self) -> usize {
        self.lock().items.len()
    }

    /// Refuses new items; the worker still drains what is queued.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    /// Applies `f` to every queued item (to cancel them all).
    pub fn for_each(&self, mut f: impl FnMut(&T)) {
        self.lock().items.iter().for_each(&mut f);
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;

    #[test]
    fn refuses_beyond_capacity_and_after_close() {
        let q = AdmissionQueue::new(2, Gauge::noop());
        assert_eq!(q.try_push(1).ok(), Some(1));
        assert_eq!(q.try_push(2).ok(), Some(2));
        assert!(matches!(q.try_push(3), Err(PushError::Full(3))));
        assert_eq!(q.pop_batch(1), Some(vec![1]));
        assert_eq!(q.try_push(4).ok(), Some(2));
        q.close();
        assert!(matches!(q.try_push(5), Err(PushError::Closed(5))));
        // Closing still lets the worker drain.
        assert_eq!(q.pop_batch(8), Some(vec![2, 4]));
        assert_eq!(q.pop_batch(8), None);
    }

    #[test]
    fn pop_waits_for_a_push() {
        let q = Arc::new(AdmissionQueue::new(4, Gauge::noop()));
        let q2 = q.clone();
        let t = std::thread::spawn(move || q2.pop_batch(1));
        std::thread::sleep(std::time::Duration::from_millis(50));
        q.try_push(7).ok();
        assert_eq!(t.join().ok().flatten(), Some(vec![7]));
    }

    #[test]
    fn close_wakes_a_waiting_worker() {
        let q: Arc<AdmissionQueue<u8>> = Arc::new(AdmissionQueue::new(1, Gauge::noop()));
        let q2 = q.clone();
        let t = std::thread::spawn(move || q2.pop_batch(1));
        std::thread::sleep(std::time::Duration::from_millis(50));
        q.close();
        assert_eq!(t.join().ok().flatten(), None);
    }
}
