//! `eval --server`: the client against small axum servers on 127.0.0.1:0 that answer canned plans,
//! with one sample failing at the HTTP level and one whose plan has no trajectory; and several URLs
//! at once: each kept busy, a dead or draining one (refused, 503) handing its samples on, a full one
//! (429) retried after its `Retry-After`.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Multipart, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::post;
use axum::{Json, Router};
use echovla::cli::eval::{report_from_server, EvalArgs};
use echovla::plan::eval::{CollisionProtocol, Convention, EvalReport};
use echovla::plan::kinematics::ViolationKind;
use echovla::plan::remote::MAX_BUSY_RETRIES;
use serde_json::{json, Value};

/// How a canned server answers.
#[derive(Clone, Copy, PartialEq)]
enum Mode {
    /// By the sample's prompt (see `plan`).
    Plans,
    /// 503 `shutting_down`, as a draining replica.
    Draining,
    /// 429 with `Retry-After: 1` to its first request, plans after that.
    FullOnce,
    /// 429 with `Retry-After: 0`, always.
    AlwaysFull,
}

struct Counters {
    mode: Mode,
    delay: Duration,
    in_flight: AtomicUsize,
    max_in_flight: AtomicUsize,
    requests: AtomicUsize,
    /// Requests whose `ego` part was a valid ego state.
    egos: AtomicUsize,
}

impl Counters {
    fn new(mode: Mode, delay_ms: u64) -> Arc<Self> {
        Arc::new(Self {
            mode,
            delay: Duration::from_millis(delay_ms),
            in_flight: AtomicUsize::new(0),
            max_in_flight: AtomicUsize::new(0),
            requests: AtomicUsize::new(0),
            egos: AtomicUsize::new(0),
        })
    }

    fn requests(&self) -> usize {
        self.requests.load(Ordering::SeqCst)
    }
}

fn refusal(status: StatusCode, code: &str, retry_after: Option<&'static str>) -> Response {
    let body = Json(json!({"error": {"code": code, "message": "canned"}}));
    match retry_after {
        Some(s) => (status, [("retry-after", s)], body).into_response(),
        None => (status, body).into_response(),
    }
}

/// In `Mode::Plans`, answers by the `prompt` part (the sample's token): "ok*" → a plan offset 0.5 m
/// sideways from the straight ground truth, "fail" → HTTP 500, "noplan" → a plan with an error and
/// no waypoints.
async fn plan(State(c): State<Arc<Counters>>, form: Multipart) -> Response {
    let first = c.requests.fetch_add(1, Ordering::SeqCst) == 0;
    let (status, body) = plan_by_prompt(&c, form).await;
    match c.mode {
        Mode::Draining => refusal(StatusCode::SERVICE_UNAVAILABLE, "shutting_down", None),
        Mode::FullOnce if first => refusal(StatusCode::TOO_MANY_REQUESTS, "queue_full", Some("1")),
        Mode::AlwaysFull => refusal(StatusCode::TOO_MANY_REQUESTS, "queue_full", Some("0")),
        _ => (status, body).into_response(),
    }
}

async fn plan_by_prompt(c: &Counters, mut form: Multipart) -> (StatusCode, Json<Value>) {
    let now = c.in_flight.fetch_add(1, Ordering::SeqCst) + 1;
    c.max_in_flight.fetch_max(now, Ordering::SeqCst);
    let (mut image, mut audio, mut prompt) = (None, None, String::new());
    while let Ok(Some(field)) = form.next_field().await {
        let name = field.name().unwrap_or("").to_string();
        let bytes = field.bytes().await.unwrap_or_default();
        match name.as_str() {
            "image" => image = Some(bytes),
            "audio" => audio = Some(bytes),
            "prompt" => prompt = String::from_utf8_lossy(&bytes).into_owned(),
            "ego" if serde_json::from_slice::<echovla::plan::ego::EgoState>(&bytes).is_ok() => {
                c.egos.fetch_add(1, Ordering::SeqCst);
            }
            _ => {}
        }
    }
    tokio::time::sleep(c.delay).await;
    c.in_flight.fetch_sub(1, Ordering::SeqCst);
    if image.as_deref() != Some(b"IMG".as_slice()) || audio.as_deref() != Some(b"WAV".as_slice()) {
        return (
            StatusCode::BAD_REQUEST,
            Json(json!({"error": "missing image or audio part"})),
        );
    }
    match prompt.as_str() {
        "fail" => (
            StatusCode::INTERNAL_SERVER_ERROR,
            Json(json!({"error": "engine crashed"})),
        ),
        "noplan" => (
            StatusCode::OK,
            Json(
                json!({"text": "I am not sure.", "plan": {"reasoning": "", "warnings": [], "error": "no trajectory field"}}),
            ),
        ),
        _ => {
            let waypoints: Vec<Value> = (1..=6)
                .map(|k| json!({"t": 0.5 * k as f64, "x": k as f64, "y": 0.5}))
                .collect();
            let mut plan = json!({"waypoints": waypoints});
            if prompt == "ok1" || prompt == "ok2" {
                plan["emotion"] = json!("urgent");
            }
            (
                StatusCode::OK,
                Json(json!({"text": "Trajectory: ...", "plan": plan})),
            )
        }
    }
}

fn start_server(counters: Arc<Counters>) -> String {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let runtime = tokio::runtime::Runtime::new().expect("a test runtime");
        runtime.block_on(async move {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
                .await
                .expect("a local port");
            tx.send(listener.local_addr().expect("a bound address"))
                .expect("the test waits for the address");
            let app = Router::new()
                .route("/v1/plan", post(plan))
                .with_state(counters);
            axum::serve(listener, app)
                .await
                .expect("the test server runs");
        });
    });
    let addr = rx
        .recv_timeout(Duration::from_secs(10))
        .expect("the server starts");
    format!("http://{addr}")
}

#[test]
fn server_samples_are_scored_and_failures_kept() {
    let counters = Counters::new(Mode::Plans, 40);
    let url = start_server(counters.clone());
    let dir = tempfile::tempdir().expect("a temp dir");
    std::fs::create_dir(dir.path().join("media")).expect("a media dir");
    std::fs::write(dir.path().join("media/cam.jpg"), b"IMG").expect("an image file");
    std::fs::write(dir.path().join("media/cmd.wav"), b"WAV").expect("an audio file");
    let straight = "[[1,0],[2,0],[3,0],[4,0],[5,0],[6,0]]";
    let mut lines = Vec::new();
    for token in ["ok1", "ok2", "fail", "ok3", "noplan", "ok4"] {
        // Only ok1 knows it is already moving at the plan's 2 m/s.
        let ego = if token == "ok1" {
            r#", "ego": {"speed_mps": 2.0, "acceleration_mps2": 0.0, "yaw_rate_rps": 0.0}"#
        } else {
            ""
        };
        lines.push(format!(
            r#"{{"token": "{token}", "image": "media/cam.jpg", "audio": "media/cmd.wav", "prompt": "{token}", "trajectory": {straight}{ego}}}"#
        ));
    }
    lines.insert(2, "{broken".into());
    lines.push(format!(
        r#"{{"token": "missing", "image": "media/nope.jpg", "audio": "media/cmd.wav", "trajectory": {straight}}}"#
    ));
    let dataset = dir.path().join("dataset.jsonl");
    std::fs::write(&dataset, lines.join("\n") + "\n").expect("a dataset file");
    let results = dir.path().join("results.jsonl");
    let args = EvalArgs {
        pred: None,
        gt: None,
        server: vec![url.clone()],
        dataset: Some(dataset.clone()),
        concurrency: 2,
        timeout_s: 30,
        results: Some(results.clone()),
        convention: Convention::Uniad,
        collision: CollisionProtocol::Box,
        name: "Ours".into(),
        json: true,
        kinematics: Default::default(),
    };
    let report = report_from_server(&args.server, &dataset, &args).expect("the evaluation runs");
    assert_eq!(report.samples, 4);
    for v in report.l2.values() {
        assert!((v.expect("scored") - 0.5).abs() < 1e-12);
    }
    assert!(counters.max_in_flight.load(Ordering::SeqCst) <= 2);
    assert_eq!(
        counters.egos.load(Ordering::SeqCst),
        1,
        "ok1's ego was sent"
    );
    // The canned plans swerve 0.5 m in the first step: infeasible whatever the start; from rest
    // (all but ok1) their first 2.2 m/s also need 8.9 m/s².
    let k = report.kinematics.as_ref().expect("a feasibility report");
    assert_eq!((k.all.plans, k.all.infeasible), (4, 4));
    assert_eq!(k.all.violations[&ViolationKind::HeadingChange], 4);
    assert_eq!(
        k.all.violations[&ViolationKind::LongitudinalAcceleration],
        3
    );
    let urgent = &k.by_emotion["urgent"];
    assert_eq!((urgent.plans, urgent.infeasible_pct), (2, Some(100.0)));
    assert_eq!(
        urgent.violations[&ViolationKind::LongitudinalAcceleration],
        1
    );
    assert_eq!(k.by_emotion["unknown"].plans, 2);
    // Every sample but the unreadable image reached the server.
    assert_eq!(counters.requests(), 6);
    let messages: Vec<(Option<usize>, &str)> = report
        .problems
        .iter()
        .map(|p| (p.line, p.message.as_str()))
        .collect();
    let has = |line: usize, text: &str| {
        messages
            .iter()
            .any(|(l, m)| *l == Some(line) && m.contains(text))
    };
    assert!(has(3, "malformed line"), "{messages:?}");
    assert!(has(4, "HTTP 500"), "{messages:?}");
    assert!(has(6, "no trajectory field"), "{messages:?}");
    assert!(has(8, "cannot read"), "{messages:?}");
    assert_eq!(report.problems.len(), 4, "{messages:?}");
    // Per-sample results keep every request, failed or not, in dataset order.
    let kept: Vec<Value> = std::fs::read_to_string(&results)
        .expect("results written")
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    let tokens: Vec<&str> = kept.iter().filter_map(|r| r["token"].as_str()).collect();
    assert_eq!(
        tokens,
        ["ok1", "ok2", "fail", "ok3", "noplan", "ok4", "missing"]
    );
    assert!(kept[2]["error"]
        .as_str()
        .is_some_and(|e| e.contains("engine crashed")));
    assert_eq!(kept[0]["waypoints"][5], json!([6.0, 0.5]));
}

#[test]
fn unreachable_server_fails_every_sample_visibly() {
    let dir = tempfile::tempdir().expect("a temp dir");
    std::fs::write(dir.path().join("a.jpg"), b"IMG").expect("an image file");
    std::fs::write(dir.path().join("a.wav"), b"WAV").expect("an audio file");
    let dataset = dir.path().join("d.jsonl");
    std::fs::write(
        &dataset,
        r#"{"token": "t", "image": "a.jpg", "audio": "a.wav", "trajectory": [[1,0],[2,0],[3,0],[4,0],[5,0],[6,0]]}"#,
    )
    .expect("a dataset file");
    // Port 9 on loopback (discard) is closed on a test machine: the connection is refused.
    let url = "http://127.0.0.1:9".to_string();
    let args = EvalArgs {
        pred: None,
        gt: None,
        server: vec![url.clone()],
        dataset: Some(dataset.clone()),
        concurrency: 1,
        timeout_s: 5,
        results: None,
        convention: Convention::Stp3,
        collision: CollisionProtocol::Occupancy,
        name: "x".into(),
        json: false,
        kinematics: Default::default(),
    };
    let report = report_from_server(&args.server, &dataset, &args).expect("the evaluation runs");
    assert_eq!(report.samples, 0);
    assert_eq!(report.problems.len(), 1);
    assert!(
        report.problems[0].message.contains("request to"),
        "{:?}",
        report.problems
    );
}

/// A dataset of `n` samples that every canned `Mode::Plans` server answers, in a temp dir.
fn plans_dataset(n: usize) -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().expect("a temp dir");
    std::fs::write(dir.path().join("cam.jpg"), b"IMG").expect("an image file");
    std::fs::write(dir.path().join("cmd.wav"), b"WAV").expect("an audio file");
    let lines: Vec<String> = (0..n)
        .map(|k| {
            format!(
                r#"{{"token": "ok{k}", "image": "cam.jpg", "audio": "cmd.wav", "prompt": "ok{k}", "trajectory": [[1,0],[2,0],[3,0],[4,0],[5,0],[6,0]]}}"#
            )
        })
        .collect();
    let dataset = dir.path().join("d.jsonl");
    std::fs::write(&dataset, lines.join("\n") + "\n").expect("a dataset file");
    (dir, dataset)
}

fn eval_over(
    urls: &[String],
    dataset: &std::path::Path,
    concurrency: usize,
) -> (EvalReport, Vec<Value>) {
    let results = dataset.with_extension("results.jsonl");
    let args = EvalArgs {
        pred: None,
        gt: None,
        server: urls.to_vec(),
        dataset: Some(dataset.to_path_buf()),
        concurrency,
        timeout_s: 30,
        results: Some(results.clone()),
        convention: Convention::Uniad,
        collision: CollisionProtocol::Box,
        name: "Ours".into(),
        json: true,
        kinematics: Default::default(),
    };
    let report = report_from_server(urls, dataset, &args).expect("the evaluation runs");
    let kept = std::fs::read_to_string(&results)
        .expect("results written")
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    (report, kept)
}

/// A loopback URL nothing listens on: a port the OS handed out, then closed.
fn refused_url() -> String {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a local port");
    let addr = listener.local_addr().expect("a bound address");
    drop(listener);
    format!("http://{addr}")
}

fn answered_by(kept: &[Value], url: &str) -> usize {
    kept.iter()
        .filter(|r| r["server"] == json!(url) && r["error"].is_null())
        .count()
}

#[test]
fn several_urls_share_the_samples_and_each_stays_busy() {
    let (a, b) = (
        Counters::new(Mode::Plans, 150),
        Counters::new(Mode::Plans, 150),
    );
    let urls = vec![
        start_server(a.clone()),
        refused_url(),
        start_server(b.clone()),
    ];
    let (_dir, dataset) = plans_dataset(16);
    let (report, kept) = eval_over(&urls, &dataset, 2);
    // The refused URL's samples went to the other two: none is lost.
    assert_eq!(report.samples, 16, "{:?}", report.problems);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    assert_eq!(a.requests() + b.requests(), 16);
    // Each live server had its two slots filled at once, and never more.
    assert_eq!(a.max_in_flight.load(Ordering::SeqCst), 2);
    assert_eq!(b.max_in_flight.load(Ordering::SeqCst), 2);
    assert_eq!(answered_by(&kept, &urls[0]), a.requests());
    assert_eq!(answered_by(&kept, &urls[2]), b.requests());
    assert_eq!(answered_by(&kept, &urls[1]), 0);
    assert!(
        a.requests() >= 4 && b.requests() >= 4,
        "{} / {}",
        a.requests(),
        b.requests()
    );
}

#[test]
fn a_draining_server_hands_its_samples_on_and_a_full_one_is_retried() {
    let plans = Counters::new(Mode::Plans, 10);
    let draining = Counters::new(Mode::Draining, 0);
    let full_once = Counters::new(Mode::FullOnce, 10);
    let urls = vec![
        start_server(draining.clone()),
        start_server(full_once.clone()),
        start_server(plans.clone()),
    ];
    let (_dir, dataset) = plans_dataset(6);
    let (report, kept) = eval_over(&urls, &dataset, 1);
    assert_eq!(report.samples, 6, "{:?}", report.problems);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    // One 503 and the draining server gets nothing more.
    assert_eq!(draining.requests(), 1);
    assert_eq!(answered_by(&kept, &urls[0]), 0);
    // The 429 cost one extra request, not a sample.
    assert_eq!(
        answered_by(&kept, &urls[1]) + answered_by(&kept, &urls[2]),
        6
    );
    assert_eq!(full_once.requests(), answered_by(&kept, &urls[1]) + 1);
}

#[test]
fn with_no_usable_server_left_the_rest_fail_with_the_reason() {
    let draining = Counters::new(Mode::Draining, 0);
    let urls = vec![start_server(draining.clone())];
    let (_dir, dataset) = plans_dataset(3);
    let (report, kept) = eval_over(&urls, &dataset, 1);
    assert_eq!(report.samples, 0);
    assert_eq!(draining.requests(), 1);
    assert_eq!(kept.len(), 3);
    for r in &kept {
        let error = r["error"].as_str().unwrap_or_default();
        assert!(error.contains("HTTP 503"), "{r}");
    }
    assert_eq!(report.problems.len(), 3, "{:?}", report.problems);
}

#[test]
fn a_server_that_stays_full_fails_the_sample_after_bounded_retries() {
    let full = Counters::new(Mode::AlwaysFull, 0);
    let urls = vec![start_server(full.clone())];
    let (_dir, dataset) = plans_dataset(1);
    let (report, kept) = eval_over(&urls, &dataset, 1);
    assert_eq!(report.samples, 0);
    assert_eq!(full.requests(), 1 + MAX_BUSY_RETRIES);
    let error = kept[0]["error"].as_str().unwrap_or_default();
    assert!(error.contains("HTTP 429"), "{error}");
    assert_eq!(kept[0]["server"], json!(urls[0]));
}
