//! An overload driver shared by `benches/overload.rs` and `tests/server_reliability.rs`: `requests`
//! plan requests at most `concurrency` at a time against a server on loopback, every one with a client
//! timeout (so none can hang the caller), some of them streamed and some of the streamed ones dropped
//! by their client after the first token. It only records what happened; the caller judges.
#![allow(dead_code)]

use std::sync::Arc;
use std::time::Duration;

use serde_json::Value;

/// The load to apply.
#[derive(Debug, Clone)]
pub struct Load {
    pub requests: usize,
    pub concurrency: usize,
    /// Request `i` is streamed (`/v1/plan?stream=true`) when `i % stream_every == 0`.
    pub stream_every: usize,
    /// Request `i` is dropped by its client after its first `token` event when
    /// `i % disconnect_every == 0` (every disconnecting request is streamed).
    pub disconnect_every: Option<usize>,
    /// The `/v1/plan` JSON body of every request.
    pub body: Value,
    /// A request refused with 429/503 is sent again after its `Retry-After`, up to this many times
    /// in all (0: never); the outcome is that of its last attempt.
    pub retries: usize,
    /// Each request's whole-exchange limit: a hang guard, not a measurement.
    pub client_timeout: Duration,
}

/// How one request ended, as its client saw it.
#[derive(Debug, Clone)]
pub enum Outcome {
    /// The response was read to its end.
    Answered {
        status: u16,
        /// `Retry-After` in whole seconds, when present and numeric.
        retry_after_s: Option<u64>,
        streamed: bool,
        body: String,
        /// Refusals before this answer (with `Load::retries`).
        refusals_before: usize,
    },
    /// The client went away after the first `token` event of a 200 stream. (A client meant to
    /// disconnect whose request was refused, or carried no token, is `Answered`.)
    Disconnected,
    /// A transport error or the client timeout.
    Failed(String),
}

impl Outcome {
    pub fn status(&self) -> Option<u16> {
        match self {
            Outcome::Answered { status, .. } => Some(*status),
            Outcome::Disconnected => Some(200),
            Outcome::Failed(_) => None,
        }
    }
}

/// Counts of a run's outcomes.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Tally {
    pub ok: usize,
    /// 429 or 503 carrying a `Retry-After` of at least one second.
    pub refused: usize,
    pub disconnected: usize,
    /// Refusals that were retried (with `Load::retries`), over all requests.
    pub retried: usize,
    /// Anything else: another status, a refusal without `Retry-After`, a streamed 200 that did not
    /// end in its plan, a transport error or a timeout. Each with a line saying what.
    pub wrong: Vec<String>,
}

pub fn tally(outcomes: &[Outcome]) -> Tally {
    let mut t = Tally::default();
    for (i, o) in outcomes.iter().enumerate() {
        if let Outcome::Answered {
            refusals_before, ..
        } = o
        {
            t.retried += refusals_before;
        }
        match o {
            Outcome::Answered {
                status: 200,
                streamed,
                body,
                ..
            } => {
                if *streamed && !body.contains("event: plan") {
                    t.wrong.push(format!(
                        "request {i}: a 200 stream without its plan: {body}"
                    ));
                } else {
                    t.ok += 1;
                }
            }
            Outcome::Answered {
                status: 429 | 503,
                retry_after_s: Some(s),
                ..
            } if *s >= 1 => t.refused += 1,
            Outcome::Disconnected => t.disconnected += 1,
            other => t.wrong.push(format!("request {i}: {other:?}")),
        }
    }
    t
}

/// Runs the load against `base` (`http://127.0.0.1:port`); outcomes in request order.
pub async fn run(base: &str, load: &Load) -> Vec<Outcome> {
    let client = match reqwest::Client::builder()
        .timeout(load.client_timeout)
        .build()
    {
        Ok(c) => c,
        Err(e) => return vec![Outcome::Failed(format!("no client: {e}")); load.requests],
    };
    let gate = Arc::new(tokio::sync::Semaphore::new(load.concurrency.max(1)));
    let mut tasks = Vec::with_capacity(load.requests);
    for i in 0..load.requests {
        let (client, gate) = (client.clone(), gate.clone());
        let url = format!("{base}/v1/plan");
        let body = load.body.clone();
        let retries = load.retries;
        let disconnect = load.disconnect_every.is_some_and(|n| i % n.max(1) == 0);
        let streamed = disconnect || i % load.stream_every.max(1) == 0;
        tasks.push(tokio::spawn(async move {
            let Ok(_permit) = gate.acquire_owned().await else {
                return Outcome::Failed("the gate closed".into());
            };
            let mut refusals = 0;
            loop {
                let outcome = one(&client, &url, &body, streamed, disconnect).await;
                match outcome {
                    Outcome::Answered {
                        status: 429 | 503,
                        retry_after_s: Some(s),
                        ..
                    } if refusals < retries => {
                        refusals += 1;
                        tokio::time::sleep(Duration::from_secs(s.min(5))).await;
                    }
                    Outcome::Answered {
                        status,
                        retry_after_s,
                        streamed,
                        body,
                        ..
                    } => {
                        return Outcome::Answered {
                            status,
                            retry_after_s,
                            streamed,
                            body,
                            refusals_before: refusals,
                        }
                    }
                    other => return other,
                }
            }
        }));
    }
    let mut outcomes = Vec::with_capacity(tasks.len());
    for t in tasks {
        outcomes.push(
            t.await
                .unwrap_or_else(|e| Outcome::Failed(format!("the client task failed: {e}"))),
        );
    }
    outcomes
}

async fn one(
    client: &reqwest::Client,
    url: &str,
    body: &Value,
    streamed: bool,
    disconnect: bool,
) -> Outcome {
    let url = if streamed {
        format!("{url}?stream=true")
    } else {
        url.to_string()
    };
    let mut r = match client.post(url).json(body).send().await {
        Ok(r) => r,
        Err(e) => return Outcome::Failed(e.to_string()),
    };
    let status = r.status().as_u16();
    let retry_after_s = r
        .headers()
        .get("retry-after")
        .and_then(|v| v.to_str().ok()?.parse().ok());
    let mut text = String::new();
    loop {
        match r.chunk().await {
            Ok(Some(bytes)) => {
                text.push_str(&String::from_utf8_lossy(&bytes));
                if disconnect && status == 200 && text.contains("event: token") {
                    // Dropping the response closes the connection under the server's stream.
                    return Outcome::Disconnected;
                }
            }
            Ok(None) => break,
            Err(e) => return Outcome::Failed(format!("status {status}, body: {e}")),
        }
    }
    Outcome::Answered {
        status,
        retry_after_s,
        streamed,
        body: text,
        refusals_before: 0,
    }
}

/// The value of one series line (`name{labels}`) in Prometheus text; 0 when absent.
pub fn metric(text: &str, series: &str) -> f64 {
    echovla::server::metrics::series_value(text, series).unwrap_or(0.0)
}
