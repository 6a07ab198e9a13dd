//! Prometheus metrics of one server: its own recorder (not the process-global one), histogram buckets
//! for every `_seconds` series, and the middleware that counts requests by route and status.

use std::sync::Arc;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;
use metrics::Unit;
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

use super::error::ErrorKind;
use crate::engine::MetricsRegistry;

pub const HTTP_REQUESTS: &str = "echovla_http_requests_total";
pub const HTTP_DURATION: &str = "echovla_http_request_duration_seconds";

/// Seconds, from a fast health check to a long generation.
const BUCKETS_S: [f64; 16] = [
    0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0,
];

#[derive(Clone)]
pub struct Metrics {
    pub registry: MetricsRegistry,
    pub handle: PrometheusHandle,
}

impl Metrics {
    pub fn new() -> Self {
        let recorder = PrometheusBuilder::new()
            .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), &BUCKETS_S)
            .map(PrometheusBuilder::build_recorder)
            // The bucket list above is a non-empty constant, the one thing that call checks.
            .expect("a non-empty bucket list is accepted");
        let handle = recorder.handle();
        let registry = MetricsRegistry::new(Arc::new(recorder));
        registry.describe_counter(
            HTTP_REQUESTS,
            None,
            "HTTP requests by route, status and error code.",
        );
        registry.describe_histogram(
            HTTP_DURATION,
            Some(Unit::Seconds),
            "Time to the response head (streams continue after it), by route.",
        );
        Self { registry, handle }
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        self.handle.render()
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

/// Counts every request by matched route (not raw path: bounded label values) and status.
pub async fn track(State(metrics): State<Metrics>, request: Request, next: Next) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let started = Instant::now();
    let response = next.run(request).await;
    let status = response.status().as_u16().to_string();
    let code = response
        .extensions()
        .get::<ErrorKind>()
        .map_or("", |k| k.code());
    metrics
        .registry
        .counter(
            HTTP_REQUESTS,
            &[("route", &route), ("status", &status), ("code", code)],
        )
        .increment(1);
    metrics
        .registry
        .histogram(HTTP_DURATION, &[("route", &route)])
        .record(started.elapsed().as_secs_f64());
    response
}

/// The value of one series (`name` or `name{labels}`, exactly as written) in Prometheus text
/// exposition, such as `GET /metrics` answers; `None` when the series is absent.
pub fn series_value(text: &str, series: &str) -> Option<f64> {
    text.lines().find_map(|l| {
        l.strip_prefix(series)?
            .strip_prefix(' ')?
            .trim()
            .parse()
            .ok()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn series_are_read_whole() {
        let text = "# TYPE a counter\na 3\na_total 5\nb{x=\"1\"} 2.5\n";
        assert_eq!(series_value(text, "a"), Some(3.0));
        assert_eq!(series_value(text, "a_total"), Some(5.0));
        assert_eq!(series_value(text, "b{x=\"1\"}"), Some(2.5));
        assert_eq!(series_value(text, "b"), None);
        assert_eq!(series_value(text, "c"), None);
    }
}
