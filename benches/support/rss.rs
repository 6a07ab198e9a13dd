//! Resident-set readings for the benches: one reading of a `/proc/<pid>/status`, and a
//! sampler that keeps the peak while a run goes on.
#![allow(dead_code)]

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// `VmRSS` of a `/proc/<pid>/status` file (`/proc/self/status` for this process), bytes; 0 when
/// unreadable.
pub fn rss_of(status_path: &str) -> u64 {
    status_bytes(status_path, "VmRSS:")
}

/// One kB field (`"VmRSS:"`, `"VmHWM:"`) of a `/proc/<pid>/status` file, in bytes; 0 when
/// unreadable.
pub fn status_bytes(status_path: &str, field: &str) -> u64 {
    std::fs::read_to_string(status_path)
        .unwrap_or_default()
        .lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(0)
        * 1024
}

/// Samples `status_path` every `every` until [`PeakSampler::stop`], keeping the largest reading.
pub struct PeakSampler {
    done: Arc<AtomicBool>,
    peak: Arc<AtomicU64>,
    task: tokio::task::JoinHandle<()>,
}

impl PeakSampler {
    pub fn start(status_path: String, every: Duration) -> PeakSampler {
        let done = Arc::new(AtomicBool::new(false));
        let peak = Arc::new(AtomicU64::new(rss_of(&status_path)));
        let task = {
            let (done, peak) = (done.clone(), peak.clone());
            tokio::spawn(async move {
                while !done.load(Ordering::Relaxed) {
                    peak.fetch_max(rss_of(&status_path), Ordering::Relaxed);
                    tokio::time::sleep(every).await;
                }
            })
        };
        PeakSampler { done, peak, task }
    }

    /// The peak so far, the sampler still running.
    pub fn peak(&self) -> u64 {
        self.peak.load(Ordering::Relaxed)
    }

    pub async fn stop(self) -> u64 {
        self.done.store(true, Ordering::Relaxed);
        let _ = self.task.await;
        self.peak.load(Ordering::Relaxed)
    }
}
