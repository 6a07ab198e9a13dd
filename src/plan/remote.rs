//! Runs an evaluation dataset through running servers' `POST /v1/plan` (multipart parts `image`,
//! `audio` and optional `prompt`): one URL or several (replicas, or a proxy in front of them), each
//! kept busy with a bounded number of requests, keeping one result per sample so that a failed
//! request stays visible.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use futures::future::LocalBoxFuture;
use futures::stream::FuturesUnordered;
use futures::StreamExt;
use serde::{Deserialize, Serialize};

use super::ego::EgoState;
use super::eval::{GroundTruth, Prediction, Problem};
use super::geometry::OrientedBox;
use super::intent::{IntentLabels, ModelIntent};
use super::kinematics::PlanChecks;
use super::types::Emotion;

/// One line of the dataset file (EVAL.md); paths are relative to the dataset file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetSample {
    pub token: String,
    pub image: String,
    pub audio: String,
    #[serde(default)]
    pub prompt: Option<String>,
    pub trajectory: Vec<[f64; 2]>,
    #[serde(default)]
    pub mask: Option<Vec<bool>>,
    #[serde(default)]
    pub objects: Option<Vec<Vec<OrientedBox>>>,
    /// Sent as the request's `ego` part; the start of the kinematic check.
    #[serde(default)]
    pub ego: Option<EgoState>,
    /// The command's emotion, meta action and acoustic arousal, when the dataset knows them.
    #[serde(flatten)]
    pub labels: IntentLabels,
}

impl DatasetSample {
    pub fn ground_truth(&self) -> GroundTruth {
        GroundTruth {
            token: self.token.clone(),
            trajectory: self.trajectory.clone(),
            mask: self.mask.clone(),
            objects: self.objects.clone(),
            ego: self.ego.clone(),
            labels: self.labels.clone(),
        }
    }
}

/// What the server answered for one sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleResult {
    pub line: usize,
    pub token: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waypoints: Option<Vec<[f64; 2]>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub text: Option<String>,
    /// The emotion in the server's plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub emotion: Option<Emotion>,
    /// The meta action and arousal in the server's plan, and the acoustic arousal it measured.
    #[serde(flatten)]
    pub intent: ModelIntent,
    /// The server's own kinematic check of the plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checks: Option<PlanChecks>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    pub latency_ms: f64,
    /// The URL that answered (absent when no server took the sample).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub server: Option<String>,
}

impl SampleResult {
    /// A prediction for scoring, or the problem that stopped it.
    pub fn to_prediction(&self, dataset: &str) -> Result<Prediction, Problem> {
        match (&self.waypoints, &self.error) {
            (Some(w), None) => Ok(Prediction {
                token: self.token.clone(),
                trajectory: w.clone(),
                emotion: self.emotion,
                intent: self.intent.clone(),
            }),
            (_, error) => Err(Problem {
                file: dataset.into(),
                line: Some(self.line),
                token: Some(self.token.clone()),
                message: format!(
                    "server: {}",
                    error.as_deref().unwrap_or("no waypoints in the response")
                ),
            }),
        }
    }
}

#[derive(Debug, Clone)]
pub struct RemoteConfig {
    /// Server base URLs, e.g. `http://127.0.0.1:8080`: one server, a proxy in front of several, or
    /// several servers (replicas).
    pub urls: Vec<String>,
    /// Directory the dataset's relative paths start from.
    pub base_dir: PathBuf,
    /// Requests in flight at once per URL.
    pub concurrency: usize,
    pub timeout: Duration,
}

/// How often one sample may be sent back to the queue by a 429 before it counts as failed.
pub const MAX_BUSY_RETRIES: usize = 5;
/// The longest wait honoured from a `Retry-After` header (and the wait when a 429 has none: 1 s).
const MAX_RETRY_AFTER: Duration = Duration::from_secs(30);

/// Why one request produced no waypoints. The first two mean the sample is not done with: it goes
/// to another server (`Unavailable`) or back to the queue (`Busy`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
enum RequestError {
    /// The connection failed or broke before a whole response, or 503 (loading, draining): this
    /// server takes no more work.
    #[error("{0}")]
    Unavailable(String),
    /// 429: the server's queue is full.
    #[error("{message}")]
    Busy {
        message: String,
        retry_after: Duration,
    },
    /// The sample failed: an HTTP error, a timeout, a bad response, no waypoints, an unreadable file.
    #[error("{0}")]
    Failed(String),
}

/// A sample waiting for a server, with how often a full queue has sent it back.
#[derive(Clone, Copy)]
struct Queued<'a> {
    line: usize,
    sample: &'a DatasetSample,
    busy_retries: usize,
}

/// What the dispatcher waits for: a finished request, or the end of a wait a 429 asked for.
enum Event<'a> {
    Answered {
        server: usize,
        queued: Queued<'a>,
        outcome: Result<Box<Answer>, RequestError>,
        latency_ms: f64,
    },
    WaitedOut {
        server: usize,
        queued: Queued<'a>,
    },
}

/// One URL: its endpoint, requests in flight (or waits) and whether it still takes work.
struct Server {
    url: String,
    endpoint: String,
    in_flight: usize,
    usable: bool,
}

/// Sends every sample; `on_done` is called once per finished sample (a progress bar). Results come
/// back in dataset order, each naming the URL that answered.
///
/// Every URL has `concurrency` slots; a slot that frees takes the next sample, so each server stays
/// busy and a faster one takes more. A URL that refuses connections, breaks one, or answers 503 gets
/// no more work and its sample goes to another; a 429 holds the slot for `Retry-After` and sends the
/// sample back to the queue (at most `MAX_BUSY_RETRIES` times). When no URL is left, the remaining
/// samples fail with the last reason.
pub async fn run_dataset(
    cfg: &RemoteConfig,
    samples: &[(usize, DatasetSample)],
    on_done: impl Fn(&SampleResult),
) -> Vec<SampleResult> {
    let client = match reqwest::Client::builder().timeout(cfg.timeout).build() {
        Ok(c) => c,
        Err(e) => {
            let message = format!("cannot build an HTTP client: {e}");
            return samples
                .iter()
                .map(|(line, s)| failed(*line, &s.token, message.clone(), 0.0, None))
                .collect();
        }
    };
    let mut dispatch = Dispatch::new(cfg, &client, samples);
    let mut results = Vec::with_capacity(samples.len());
    loop {
        dispatch.fill_slots();
        let Some(event) = dispatch.running.next().await else {
            break;
        };
        if let Some(result) = dispatch.settle(event) {
            on_done(&result);
            results.push(result);
        }
    }
    for result in dispatch.unplaced() {
        on_done(&result);
        results.push(result);
    }
    results.sort_by_key(|r| r.line);
    results
}

/// The samples waiting, the servers and their slots, and the requests (or waits) in flight.
struct Dispatch<'a> {
    client: &'a reqwest::Client,
    base_dir: &'a Path,
    slots: usize,
    servers: Vec<Server>,
    queue: VecDeque<Queued<'a>>,
    running: FuturesUnordered<LocalBoxFuture<'a, Event<'a>>>,
    last_unavailable: String,
}

impl<'a> Dispatch<'a> {
    fn new(
        cfg: &'a RemoteConfig,
        client: &'a reqwest::Client,
        samples: &'a [(usize, DatasetSample)],
    ) -> Self {
        let servers = cfg
            .urls
            .iter()
            .map(|url| Server {
                url: url.clone(),
                endpoint: format!("{}/v1/plan", url.trim_end_matches('/')),
                in_flight: 0,
                usable: true,
            })
            .collect();
        let queue = samples
            .iter()
            .map(|(line, sample)| Queued {
                line: *line,
                sample,
                busy_retries: 0,
            })
            .collect();
        Self {
            client,
            base_dir: &cfg.base_dir,
            slots: cfg.concurrency.max(1),
            servers,
            queue,
            running: FuturesUnordered::new(),
            last_unavailable: String::from("no server URL was given"),
        }
    }

    /// Gives queued samples to free slots, one slot per usable URL per round, so that every server
    /// starts with work.
    fn fill_slots(&mut self) {
        for _ in 0..self.slots {
            for (server, s) in self.servers.iter_mut().enumerate() {
                if !s.usable || s.in_flight >= self.slots {
                    continue;
                }
                let Some(queued) = self.queue.pop_front() else {
                    return;
                };
                s.in_flight += 1;
                let (client, base, endpoint) = (self.client, self.base_dir, s.endpoint.clone());
                self.running.push(Box::pin(async move {
                    let started = Instant::now();
                    let outcome = request(client, &endpoint, base, queued.sample)
                        .await
                        .map(Box::new);
                    Event::Answered {
                        server,
                        queued,
                        outcome,
                        latency_ms: started.elapsed().as_secs_f64() * 1e3,
                    }
                }));
            }
        }
    }

    /// Frees the event's slot and returns the sample's result if it is done; a sample a server did
    /// not take goes back to the queue.
    fn settle(&mut self, event: Event<'a>) -> Option<SampleResult> {
        let (server, queued, outcome, latency_ms) = match event {
            Event::WaitedOut { server, queued } => {
                self.servers[server].in_flight -= 1;
                self.queue.push_front(queued);
                return None;
            }
            Event::Answered {
                server,
                queued,
                outcome,
                latency_ms,
            } => (server, queued, outcome, latency_ms),
        };
        let s = &mut self.servers[server];
        s.in_flight -= 1;
        let (line, token) = (queued.line, &queued.sample.token);
        match outcome {
            Ok(answer) => Some(SampleResult {
                line,
                token: token.clone(),
                waypoints: Some(answer.waypoints),
                text: answer.text,
                emotion: answer.emotion,
                intent: answer.intent,
                checks: answer.checks,
                error: None,
                latency_ms,
                server: Some(s.url.clone()),
            }),
            Err(RequestError::Unavailable(message)) => {
                s.usable = false;
                self.last_unavailable = message;
                self.queue.push_front(queued);
                None
            }
            Err(RequestError::Busy { retry_after, .. })
                if queued.busy_retries < MAX_BUSY_RETRIES =>
            {
                // The slot stays taken while the server asked to wait.
                s.in_flight += 1;
                let queued = Queued {
                    busy_retries: queued.busy_retries + 1,
                    ..queued
                };
                self.running.push(Box::pin(async move {
                    tokio::time::sleep(retry_after).await;
                    Event::WaitedOut { server, queued }
                }));
                None
            }
            Err(e) => Some(failed(
                line,
                token,
                e.to_string(),
                latency_ms,
                Some(s.url.clone()),
            )),
        }
    }

    /// Once nothing is in flight: the samples no usable server was left to take, failed with the
    /// last reason a server gave.
    fn unplaced(self) -> impl Iterator<Item = SampleResult> + 'a {
        let reason = self.last_unavailable;
        self.queue
            .into_iter()
            .map(move |left| failed(left.line, &left.sample.token, reason.clone(), 0.0, None))
    }
}

fn failed(
    line: usize,
    token: &str,
    message: String,
    latency_ms: f64,
    server: Option<String>,
) -> SampleResult {
    SampleResult {
        line,
        token: token.into(),
        waypoints: None,
        text: None,
        emotion: None,
        intent: ModelIntent::default(),
        checks: None,
        error: Some(message),
        latency_ms,
        server,
    }
}

#[derive(Deserialize)]
struct PlanResponse {
    #[serde(default)]
    text: Option<String>,
    plan: ResponsePlan,
}

#[derive(Deserialize)]
struct ResponsePlan {
    #[serde(default)]
    waypoints: Option<Vec<ResponseWaypoint>>,
    #[serde(default)]
    error: Option<String>,
    #[serde(default)]
    emotion: Option<Emotion>,
    #[serde(default)]
    meta_action: Option<String>,
    #[serde(default)]
    arousal: Option<f64>,
    #[serde(default)]
    acoustic_arousal: Option<ResponseArousal>,
    #[serde(default)]
    checks: Option<PlanChecks>,
}

#[derive(Deserialize)]
struct ResponseArousal {
    arousal: f64,
}

/// What a sample's answer contributes to the evaluation.
struct Answer {
    text: Option<String>,
    waypoints: Vec<[f64; 2]>,
    emotion: Option<Emotion>,
    intent: ModelIntent,
    checks: Option<PlanChecks>,
}

#[derive(Deserialize)]
struct ResponseWaypoint {
    x: f64,
    y: f64,
}

async fn request(
    client: &reqwest::Client,
    endpoint: &str,
    base: &Path,
    sample: &DatasetSample,
) -> Result<Answer, RequestError> {
    let mut form = reqwest::multipart::Form::new()
        .part("image", file_part(base, &sample.image).await?)
        .part("audio", file_part(base, &sample.audio).await?);
    if let Some(prompt) = &sample.prompt {
        form = form.text("prompt", prompt.clone());
    }
    let transport = |what: &str, e: reqwest::Error| {
        let message = format!("{what} {endpoint} failed: {e}");
        // A timeout is the user's limit on a slow answer, not a server that went away.
        if e.is_timeout() {
            RequestError::Failed(message)
        } else {
            RequestError::Unavailable(message)
        }
    };
    if let Some(ego) = &sample.ego {
        let json = serde_json::to_string(ego)
            .map_err(|e| RequestError::Failed(format!("serialising ego: {e}")))?;
        form = form.text("ego", json);
    }
    let response = client
        .post(endpoint)
        .multipart(form)
        .send()
        .await
        .map_err(|e| transport("request to", e))?;
    let status = response.status();
    let retry_after = retry_after(response.headers());
    let body = response
        .text()
        .await
        .map_err(|e| transport("reading the response from", e))?;
    if !status.is_success() {
        let snippet: String = body.chars().take(300).collect();
        let message = format!("HTTP {status} from {endpoint}: {snippet}");
        return Err(match status {
            reqwest::StatusCode::SERVICE_UNAVAILABLE => RequestError::Unavailable(message),
            reqwest::StatusCode::TOO_MANY_REQUESTS => RequestError::Busy {
                message,
                retry_after,
            },
            _ => RequestError::Failed(message),
        });
    }
    let parsed: PlanResponse = serde_json::from_str(&body)
        .map_err(|e| RequestError::Failed(format!("the response is not a plan response: {e}")))?;
    match parsed.plan.waypoints {
        Some(w) => Ok(Answer {
            text: parsed.text,
            waypoints: w.iter().map(|p| [p.x, p.y]).collect(),
            emotion: parsed.plan.emotion,
            intent: ModelIntent {
                meta_action: parsed.plan.meta_action,
                arousal: parsed.plan.arousal,
                acoustic_arousal: parsed.plan.acoustic_arousal.map(|a| a.arousal),
            },
            checks: parsed.plan.checks,
        }),
        None => Err(RequestError::Failed(format!(
            "the plan has no waypoints: {}",
            parsed.plan.error.as_deref().unwrap_or("no reason given")
        ))),
    }
}

/// `Retry-After` in whole seconds (the form echovla sends), capped; 1 s when absent or unreadable.
fn retry_after(headers: &reqwest::header::HeaderMap) -> Duration {
    headers
        .get(reqwest::header::RETRY_AFTER)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok())
        .map_or(Duration::from_secs(1), |s| {
            Duration::from_secs(s).min(MAX_RETRY_AFTER)
        })
}

async fn file_part(base: &Path, rel: &str) -> Result<reqwest::multipart::Part, RequestError> {
    let path = base.join(rel);
    let bytes = tokio::fs::read(&path)
        .await
        .map_err(|e| RequestError::Failed(format!("cannot read {}: {e}", path.display())))?;
    let name = path
        .file_name()
        .map_or_else(|| rel.to_string(), |n| n.to_string_lossy().into_owned());
    Ok(reqwest::multipart::Part::bytes(bytes).file_name(name))
}
