//! Runs an evaluation dataset through a running server's `POST /v1/plan` (multipart parts `image`,
//! `audio` and optional `prompt`) with bounded concurrency, keeping one result per sample so that a
//! failed request stays visible.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use futures::StreamExt;
use serde::{Deserialize, Serialize};

use super::ego::EgoState;
use super::eval::{GroundTruth, Prediction, Problem};
use super::geometry::OrientedBox;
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
}

impl DatasetSample {
    pub fn ground_truth(&self) -> GroundTruth {
        GroundTruth {
            token: self.token.clone(),
            trajectory: self.trajectory.clone(),
            mask: self.mask.clone(),
            objects: self.objects.clone(),
            ego: self.ego.clone(),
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
    /// The server's own kinematic check of the plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checks: Option<PlanChecks>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    pub latency_ms: f64,
}

impl SampleResult {
    /// A prediction for scoring, or the problem that stopped it.
    pub fn to_prediction(&self, dataset: &str) -> Result<Prediction, Problem> {
        match (&self.waypoints, &self.error) {
            (Some(w), None) => Ok(Prediction {
                token: self.token.clone(),
                trajectory: w.clone(),
                emotion: self.emotion,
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
    /// Server base URL, e.g. `http://127.0.0.1:8080`.
    pub url: String,
    /// Directory the dataset's relative paths start from.
    pub base_dir: PathBuf,
    pub concurrency: usize,
    pub timeout: Duration,
}

/// Sends every sample; `on_done` is called once per finished sample (a progress bar). Results come
/// back in dataset order.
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
                .map(|(line, s)| failed(*line, &s.token, message.clone(), 0.0))
                .collect();
        }
    };
    let endpoint = format!("{}/v1/plan", cfg.url.trim_end_matches('/'));
    let mut results: Vec<SampleResult> = futures::stream::iter(samples)
        .map(|(line, sample)| {
            let (client, endpoint, on_done) = (&client, &endpoint, &on_done);
            async move {
                let started = Instant::now();
                let outcome = request(client, endpoint, &cfg.base_dir, sample).await;
                let ms = started.elapsed().as_secs_f64() * 1e3;
                let result = match outcome {
                    Ok(answer) => SampleResult {
                        line: *line,
                        token: sample.token.clone(),
                        waypoints: Some(answer.waypoints),
                        text: answer.text,
                        emotion: answer.emotion,
                        checks: answer.checks,
                        error: None,
                        latency_ms: ms,
                    },
                    Err(message) => failed(*line, &sample.token, message, ms),
                };
                on_done(&result);
                result
            }
        })
        .buffer_unordered(cfg.concurrency.max(1))
        .collect()
        .await;
    results.sort_by_key(|r| r.line);
    results
}

fn failed(line: usize, token: &str, message: String, latency_ms: f64) -> SampleResult {
    SampleResult {
        line,
        token: token.into(),
        waypoints: None,
        text: None,
        emotion: None,
        checks: None,
        error: Some(message),
        latency_ms,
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
    checks: Option<PlanChecks>,
}

/// What a sample's answer contributes to the evaluation.
struct Answer {
    text: Option<String>,
    waypoints: Vec<[f64; 2]>,
    emotion: Option<Emotion>,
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
) -> Result<Answer, String> {
    let mut form = reqwest::multipart::Form::new()
        .part("image", file_part(base, &sample.image).await?)
        .part("audio", file_part(base, &sample.audio).await?);
    if let Some(prompt) = &sample.prompt {
        form = form.text("prompt", prompt.clone());
    }
    if let Some(ego) = &sample.ego {
        let json = serde_json::to_string(ego).map_err(|e| format!("serialising ego: {e}"))?;
        form = form.text("ego", json);
    }
    let response = client
        .post(endpoint)
        .multipart(form)
        .send()
        .await
        .map_err(|e| format!("request to {endpoint} failed: {e}"))?;
    let status = response.status();
    let body = response
        .text()
        .await
        .map_err(|e| format!("reading the response from {endpoint}: {e}"))?;
    if !status.is_success() {
        let snippet: String = body.chars().take(300).collect();
        return Err(format!("HTTP {status}: {snippet}"));
    }
    let parsed: PlanResponse = serde_json::from_str(&body)
        .map_err(|e| format!("the response is not a plan response: {e}"))?;
    match parsed.plan.waypoints {
        Some(w) => Ok(Answer {
            text: parsed.text,
            waypoints: w.iter().map(|p| [p.x, p.y]).collect(),
            emotion: parsed.plan.emotion,
            checks: parsed.plan.checks,
        }),
        None => Err(format!(
            "the plan has no waypoints: {}",
            parsed.plan.error.as_deref().unwrap_or("no reason given")
        )),
    }
}

async fn file_part(base: &Path, rel: &str) -> Result<reqwest::multipart::Part, String> {
    let path = base.join(rel);
    let bytes = tokio::fs::read(&path)
        .await
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let name = path
        .file_name()
        .map_or_else(|| rel.to_string(), |n| n.to_string_lossy().into_owned());
    Ok(reqwest::multipart::Part::bytes(bytes).file_name(name))
}
