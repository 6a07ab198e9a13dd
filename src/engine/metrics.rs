//! The engine's metrics, recorded through the `metrics` facade on a recorder the caller owns (no
//! global recorder: two servers in one process, as in the tests, keep separate numbers).

use std::sync::Arc;

use metrics::{Counter, Gauge, Histogram, Key, Label, Level, Metadata, Recorder, Unit};

use super::cancel::CancelReason;

const METADATA: Metadata<'static> = Metadata::new("echovla", Level::INFO, Some(module_path!()));

/// A recorder plus helpers to register labelled series on it.
#[derive(Clone)]
pub struct MetricsRegistry {
    recorder: Arc<dyn Recorder + Send + Sync>,
}

impl MetricsRegistry {
    pub fn new(recorder: Arc<dyn Recorder + Send + Sync>) -> Self {
        Self { recorder }
    }

    /// A registry that records nothing (for engines whose numbers nobody reads).
    pub fn noop() -> Self {
        Self::new(Arc::new(metrics::NoopRecorder))
    }

    fn key(name: &'static str, labels: &[(&'static str, &str)]) -> Key {
        let labels: Vec<Label> = labels
            .iter()
            .map(|(k, v)| Label::new(*k, v.to_string()))
            .collect();
        Key::from_parts(name, labels)
    }

    pub fn counter(&self, name: &'static str, labels: &[(&'static str, &str)]) -> Counter {
        self.recorder
            .register_counter(&Self::key(name, labels), &METADATA)
    }

    pub fn gauge(&self, name: &'static str, labels: &[(&'static str, &str)]) -> Gauge {
        self.recorder
            .register_gauge(&Self::key(name, labels), &METADATA)
    }

    pub fn histogram(&self, name: &'static str, labels: &[(&'static str, &str)]) -> Histogram {
        self.recorder
            .register_histogram(&Self::key(name, labels), &METADATA)
    }

    pub fn describe_counter(&self, name: &'static str, unit: Option<Unit>, help: &'static str) {
        self.recorder
            .describe_counter(name.into(), unit, help.into());
    }

    pub fn describe_gauge(&self, name: &'static str, unit: Option<Unit>, help: &'static str) {
        self.recorder.describe_gauge(name.into(), unit, help.into());
    }

    pub fn describe_histogram(&self, name: &'static str, unit: Option<Unit>, help: &'static str) {
        self.recorder
            .describe_histogram(name.into(), unit, help.into());
    }
}

pub const QUEUE_DEPTH: &str = "echovla_queue_depth";
pub const IN_FLIGHT: &str = "echovla_in_flight";
pub const CANCELLATIONS: &str = "echovla_cancellations_total";
pub const GENERATED_TOKENS: &str = "echovla_generated_tokens_total";
pub const JOBS: &str = "echovla_jobs_total";
pub const TTFT: &str = "echovla_time_to_first_token_seconds";
pub const QUEUE_WAIT: &str = "echovla_queue_wait_seconds";
pub const JOB_DURATION: &str = "echovla_job_duration_seconds";
pub const DECODE_BATCH: &str = "echovla_decode_batch_size";
pub const PREFIX_LOOKUPS: &str = "echovla_prefix_cache_lookups_total";
pub const PREFIX_HITS: &str = "echovla_prefix_cache_hits_total";
pub const PREFIX_HIT_TOKENS: &str = "echovla_prefix_cache_hit_tokens_total";
pub const PREFIX_BYTES: &str = "echovla_prefix_cache_bytes";

/// How a job ended: the `outcome` label of [`JOBS`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Ok,
    ClientError,
    ServerError,
    Cancelled,
    Panicked,
}

impl Outcome {
    pub const ALL: [Outcome; 5] = [
        Outcome::Ok,
        Outcome::ClientError,
        Outcome::ServerError,
        Outcome::Cancelled,
        Outcome::Panicked,
    ];

    /// The `outcome` label's value.
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Ok => "ok",
            Outcome::ClientError => "client_error",
            Outcome::ServerError => "server_error",
            Outcome::Cancelled => "cancelled",
            Outcome::Panicked => "panicked",
        }
    }
}

/// Handles to every engine series, registered once.
#[derive(Clone)]
pub struct EngineMetrics {
    pub queue_depth: Gauge,
    pub in_flight: Gauge,
    pub generated_tokens: Counter,
    pub ttft: Histogram,
    pub queue_wait: Histogram,
    pub job_duration: Histogram,
    /// Sequences in each batched decode step.
    pub decode_batch: Histogram,
    prefix_lookups: Counter,
    prefix_hits: Counter,
    prefix_hit_tokens: Counter,
    prefix_bytes: Gauge,
    registry: MetricsRegistry,
}

impl EngineMetrics {
    pub fn new(registry: &MetricsRegistry) -> Self {
        let r = registry;
        r.describe_gauge(
            QUEUE_DEPTH,
            None,
            "Requests waiting in the admission queue.",
        );
        r.describe_gauge(IN_FLIGHT, None, "Requests the model worker is running now.");
        r.describe_counter(CANCELLATIONS, None, "Requests stopped early, by reason.");
        r.describe_counter(
            GENERATED_TOKENS,
            None,
            "Tokens generated, cancelled requests included.",
        );
        r.describe_counter(JOBS, None, "Requests that reached the engine, by outcome.");
        r.describe_histogram(
            TTFT,
            Some(Unit::Seconds),
            "Submission to first generated token.",
        );
        r.describe_histogram(
            QUEUE_WAIT,
            Some(Unit::Seconds),
            "Time spent in the admission queue.",
        );
        r.describe_histogram(
            JOB_DURATION,
            Some(Unit::Seconds),
            "Submission to the end of the job.",
        );
        r.describe_histogram(
            DECODE_BATCH,
            None,
            "Sequences decoded together in one batched step (continuous batching).",
        );
        r.describe_counter(
            PREFIX_LOOKUPS,
            None,
            "Prompts looked up in the prefix cache.",
        );
        r.describe_counter(PREFIX_HITS, None, "Prompts that found a cached prefix.");
        r.describe_counter(
            PREFIX_HIT_TOKENS,
            None,
            "Prompt tokens restored from the prefix cache instead of prefilled.",
        );
        r.describe_gauge(PREFIX_BYTES, None, "Bytes of KV held by the prefix cache.");
        // Register every labelled series at zero so that scrapers see them before the first event.
        for reason in CancelReason::ALL {
            let _ = r.counter(CANCELLATIONS, &[("reason", reason.as_str())]);
        }
        for outcome in Outcome::ALL {
            let _ = r.counter(JOBS, &[("outcome", outcome.as_str())]);
        }
        Self {
            queue_depth: r.gauge(QUEUE_DEPTH, &[]),
            in_flight: r.gauge(IN_FLIGHT, &[]),
            generated_tokens: r.counter(GENERATED_TOKENS, &[]),
            ttft: r.histogram(TTFT, &[]),
            queue_wait: r.histogram(QUEUE_WAIT, &[]),
            job_duration: r.histogram(JOB_DURATION, &[]),
            decode_batch: r.histogram(DECODE_BATCH, &[]),
            prefix_lookups: r.counter(PREFIX_LOOKUPS, &[]),
            prefix_hits: r.counter(PREFIX_HITS, &[]),
            prefix_hit_tokens: r.counter(PREFIX_HIT_TOKENS, &[]),
            prefix_bytes: r.gauge(PREFIX_BYTES, &[]),
            registry: registry.clone(),
        }
    }

    /// Copies the backend's prefix-cache counters (they count in the pipeline).
    pub fn prefix_cache(&self, stats: &crate::pipeline::prefix_cache::PrefixCacheStats) {
        self.prefix_lookups.absolute(stats.lookups);
        self.prefix_hits.absolute(stats.hits);
        self.prefix_hit_tokens.absolute(stats.hit_tokens);
        self.prefix_bytes.set(stats.bytes as f64);
    }

    pub fn cancelled(&self, reason: CancelReason) {
        self.registry
            .counter(CANCELLATIONS, &[("reason", reason.as_str())])
            .increment(1);
    }

    pub fn outcome(&self, outcome: Outcome) {
        self.registry
            .counter(JOBS, &[("outcome", outcome.as_str())])
            .increment(1);
    }
}
