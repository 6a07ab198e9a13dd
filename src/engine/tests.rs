//! Engine behaviour on a scripted backend: streaming, admission, cancellation, deadlines, panics.

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use metrics_exporter_prometheus::PrometheusBuilder;

use super::*;
use crate::generate::{FinishReason, Usage};
use crate::pipeline::{GenerateOutput, PipelineError, Timings};
use crate::prompt::conversation::{Message, Part};

/// Emits `tokens` deltas `"t0 "`, `"t1 "`, … `delay` apart; the prompt `"panic"` panics and `"bad"`
/// is a client error. Counts the deltas it produced in total.
struct Scripted {
    tokens: usize,
    delay: Duration,
    produced: Arc<AtomicUsize>,
}

impl Backend for Scripted {
    fn model_name(&self) -> String {
        "scripted".into()
    }

    fn run(
        &mut self,
        task: &Task,
        on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
    ) -> Result<Completion, PipelineError> {
        let Task::Chat { conversation, .. } = task else {
            return Err(PipelineError::InvalidRequest("chat only".into()));
        };
        let prompt = match conversation.first().and_then(|m| m.parts.first()) {
            Some(Part::Text(t)) => t.clone(),
            _ => String::new(),
        };
        match prompt.as_str() {
            "panic" => panic!("scripted panic"),
            "bad" => return Err(PipelineError::InvalidRequest("bad prompt".into())),
            _ => {}
        }
        let tokens = if prompt == "short" { 1 } else { self.tokens };
        let mut text = String::new();
        let mut finish_reason = FinishReason::Length;
        let mut n = 0;
        for i in 0..tokens {
            std::thread::sleep(self.delay);
            let delta = format!("t{i} ");
            text.push_str(&delta);
            n += 1;
            self.produced.fetch_add(1, Ordering::SeqCst);
            if on_text(&delta).is_break() {
                finish_reason = FinishReason::Cancelled;
                break;
            }
        }
        Ok(Completion {
            generation: GenerateOutput {
                text,
                finish_reason,
                usage: Usage::new(3, n),
                timings: Timings::default(),
                generated_ids: vec![],
            },
            plan: Default::default(),
        })
    }
}

struct Setup {
    engine: Engine,
    produced: Arc<AtomicUsize>,
    prometheus: metrics_exporter_prometheus::PrometheusHandle,
}

fn setup(queue_capacity: usize, tokens: usize, delay_ms: u64) -> Setup {
    let recorder = PrometheusBuilder::new().build_recorder();
    let prometheus = recorder.handle();
    let registry = MetricsRegistry::new(Arc::new(recorder));
    let produced = Arc::new(AtomicUsize::new(0));
    let counter = produced.clone();
    let engine = Engine::start(
        &EngineConfig {
            queue_capacity,
            ..EngineConfig::default()
        },
        &registry,
        move || {
            Ok(Scripted {
                tokens,
                delay: Duration::from_millis(delay_ms),
                produced: counter,
            })
        },
    );
    let until = Instant::now() + Duration::from_secs(5);
    while engine.state() == EngineState::Loading && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(5));
    }
    Setup {
        engine,
        produced,
        prometheus,
    }
}

fn chat(prompt: &str) -> Submission {
    Submission {
        id: prompt.into(),
        task: Task::Chat {
            conversation: vec![Message::text("user", prompt)],
            options: Default::default(),
            ego: None,
        },
        deadline: None,
    }
}

/// The series' value once it reaches `want`, or its last value after two seconds.
async fn eventually(s: &Setup, series: &str, want: f64) -> f64 {
    let until = Instant::now() + Duration::from_secs(2);
    loop {
        let v = metric(&s.prometheus.render(), series);
        if v >= want || Instant::now() > until {
            return v;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

fn metric(text: &str, series: &str) -> f64 {
    crate::server::metrics::series_value(text, series).unwrap_or(f64::NAN)
}

#[tokio::test]
async fn streams_tokens_then_the_completion() {
    let s = setup(4, 3, 1);
    assert_eq!(s.engine.model_name().as_deref(), Some("scripted"));
    let mut job = s.engine.submit(chat("hi")).expect("admitted");
    let mut deltas = Vec::new();
    let completion = loop {
        match job.next().await {
            Some(Event::Token(t)) => deltas.push(t),
            Some(Event::Started) => {}
            Some(Event::Done(result)) => break (*result).expect("completes"),
            Some(Event::StepDone(_)) | None => panic!("stream ended without Done"),
        }
    };
    assert_eq!(deltas, ["t0 ", "t1 ", "t2 "]);
    assert_eq!(completion.generation.text, "t0 t1 t2 ");
    assert!(job.next().await.is_none(), "nothing after Done");
    let text = s.prometheus.render();
    assert_eq!(metric(&text, "echovla_generated_tokens_total"), 3.0);
    assert_eq!(metric(&text, "echovla_jobs_total{outcome=\"ok\"}"), 1.0);
}

#[tokio::test]
async fn a_full_queue_refuses_with_a_retry_hint() {
    let s = setup(1, 50, 10);
    let mut running = s.engine.submit(chat("a")).expect("admitted");
    assert!(matches!(running.next().await, Some(Event::Started)));
    s.engine.check_admission().expect("room for one");
    let _queued = s.engine.submit(chat("b")).expect("one slot in the queue");
    assert!(
        matches!(
            s.engine.check_admission(),
            Err(EngineError::QueueFull { capacity: 1, .. })
        ),
        "the check refuses as submit does"
    );
    match s.engine.submit(chat("c")) {
        Err(EngineError::QueueFull {
            capacity,
            retry_after_s,
        }) => {
            assert_eq!(capacity, 1);
            assert!(retry_after_s >= 1);
        }
        other => panic!("expected QueueFull, got {other:?}"),
    }
    s.engine.cancel_all(CancelReason::Shutdown);
}

#[tokio::test]
async fn a_panic_is_contained_and_the_next_request_served() {
    let s = setup(4, 2, 0);
    match s
        .engine
        .submit(chat("panic"))
        .expect("admitted")
        .finish()
        .await
    {
        Err(EngineError::Panicked(message)) => assert!(message.contains("scripted panic")),
        other => panic!("expected Panicked, got {other:?}"),
    }
    let ok = s
        .engine
        .submit(chat("after"))
        .expect("admitted")
        .finish()
        .await;
    assert_eq!(ok.expect("served").generation.text, "t0 t1 ");
    match s
        .engine
        .submit(chat("bad"))
        .expect("admitted")
        .finish()
        .await
    {
        Err(e) => assert!(e.is_client_error(), "{e}"),
        Ok(_) => panic!("expected a client error"),
    }
    let text = s.prometheus.render();
    assert_eq!(
        metric(&text, "echovla_jobs_total{outcome=\"panicked\"}"),
        1.0
    );
    assert_eq!(
        metric(&text, "echovla_jobs_total{outcome=\"client_error\"}"),
        1.0
    );
}

#[tokio::test]
async fn dropping_the_handle_stops_generation() {
    let s = setup(4, 1000, 2);
    let mut job = s.engine.submit(chat("long")).expect("admitted");
    while !matches!(job.next().await, Some(Event::Token(_))) {}
    drop(job);
    // The next job runs only after the first one stopped.
    let next = s
        .engine
        .submit(chat("short"))
        .expect("admitted")
        .finish()
        .await;
    assert!(next.is_ok());
    let produced = s.produced.load(Ordering::SeqCst);
    assert!(
        produced < 100,
        "the first job ran on after its client left: {produced} tokens"
    );
    let text = s.prometheus.render();
    assert_eq!(
        metric(&text, "echovla_cancellations_total{reason=\"client_gone\"}"),
        1.0
    );
}

#[tokio::test]
async fn a_deadline_stops_a_running_job() {
    let s = setup(4, 1000, 2);
    let mut submission = chat("slow");
    submission.deadline = Some(Instant::now() + Duration::from_millis(50));
    let result = s
        .engine
        .submit(submission)
        .expect("admitted")
        .finish()
        .await;
    assert!(
        matches!(result, Err(EngineError::DeadlineExceeded)),
        "{result:?}"
    );
    // The handle answers at the deadline; the worker stops at its next token and records why.
    assert_eq!(
        eventually(&s, "echovla_cancellations_total{reason=\"deadline\"}", 1.0).await,
        1.0
    );
    assert!(s.produced.load(Ordering::SeqCst) < 200);
}

#[tokio::test]
async fn a_deadline_answers_on_time_while_queued() {
    let s = setup(4, 1000, 2);
    let mut running = s.engine.submit(chat("long")).expect("admitted");
    assert!(matches!(running.next().await, Some(Event::Started)));
    let mut queued = chat("queued");
    queued.deadline = Some(Instant::now() + Duration::from_millis(50));
    let started = Instant::now();
    let result = s.engine.submit(queued).expect("admitted").finish().await;
    assert!(
        matches!(result, Err(EngineError::DeadlineExceeded)),
        "{result:?}"
    );
    assert!(
        started.elapsed() < Duration::from_millis(1000),
        "{:?}",
        started.elapsed()
    );
    drop(running);
    // The worker skips the expired job without running it and records why.
    let next = s
        .engine
        .submit(chat("short"))
        .expect("admitted")
        .finish()
        .await;
    assert!(next.is_ok());
    assert_eq!(
        eventually(&s, "echovla_cancellations_total{reason=\"deadline\"}", 1.0).await,
        1.0
    );
    assert!(s.produced.load(Ordering::SeqCst) < 200);
}

#[tokio::test]
async fn explicit_cancel_and_shutdown() {
    let s = setup(4, 1000, 2);
    let mut first = s.engine.submit(chat("first")).expect("admitted");
    assert!(matches!(first.next().await, Some(Event::Started)));
    let second = s.engine.submit(chat("second")).expect("admitted");
    first.cancel();
    assert!(matches!(
        first.finish().await,
        Err(EngineError::Cancelled(CancelReason::Requested))
    ));
    s.engine.begin_drain();
    assert!(matches!(
        s.engine.submit(chat("late")),
        Err(EngineError::ShuttingDown)
    ));
    s.engine.cancel_all(CancelReason::Shutdown);
    assert!(matches!(
        second.finish().await,
        Err(EngineError::Cancelled(CancelReason::Shutdown))
    ));
    assert!(s.engine.wait_stopped(Duration::from_secs(5)));
}

#[tokio::test]
async fn loading_and_failed_loads_refuse_work() {
    let registry = MetricsRegistry::noop();
    let (tx, rx) = std::sync::mpsc::channel::<()>();
    let engine = Engine::start(&EngineConfig::default(), &registry, move || {
        let _ = rx.recv();
        Err::<Scripted, _>("no weights here".to_string())
    });
    assert!(matches!(
        engine.submit(chat("x")),
        Err(EngineError::Loading)
    ));
    let _ = tx.send(());
    assert!(engine.wait_stopped(Duration::from_secs(5)));
    assert_eq!(
        engine.state(),
        EngineState::Failed("no weights here".into())
    );
    assert!(matches!(
        engine.submit(chat("x")),
        Err(EngineError::LoadFailed(_))
    ));
}

#[tokio::test]
async fn the_pipeline_backend_takes_prepared_requests_only() {
    let registry = MetricsRegistry::new(Arc::new(PrometheusBuilder::new().build_recorder()));
    let engine = Engine::start(&EngineConfig::default(), &registry, || {
        let pipeline = crate::pipeline::Pipeline::demo(&candle_core::Device::Cpu)
            .map_err(|e| e.to_string())?;
        PipelineBackend::new(pipeline).map_err(|e| e.to_string())
    });
    let until = Instant::now() + Duration::from_secs(30);
    while engine.state() == EngineState::Loading && Instant::now() < until {
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let pre = engine
        .preprocessor()
        .expect("ready")
        .expect("the pipeline backend publishes its preprocessor");
    // A request that skipped the validation stage would make the worker preprocess: refused.
    match engine
        .submit(chat("turn left"))
        .expect("admitted")
        .finish()
        .await
    {
        Err(EngineError::Backend(e)) => {
            assert!(matches!(*e, PipelineError::ServerFault(_)), "{e}")
        }
        other => panic!("expected a server fault, got {other:?}"),
    }
    let options = crate::pipeline::request::RequestOptions {
        generate: crate::pipeline::GenerateOptions {
            max_new_tokens: 2,
            ..Default::default()
        },
        ..Default::default()
    };
    let prepared = pre
        .prepare_chat(&vec![Message::text("user", "turn left")], options, None)
        .expect("a valid chat");
    let prompt_tokens = prepared.prompt_tokens();
    let done = engine
        .submit(Submission {
            id: "prepared".into(),
            task: Task::Prepared(Box::new(prepared)),
            deadline: None,
        })
        .expect("admitted")
        .finish()
        .await
        .expect("served");
    assert_eq!(done.generation.usage.prompt_tokens, prompt_tokens);
    assert_eq!(done.generation.usage.completion_tokens, 2);
    let threads = pre.threads();
    assert!(!threads.contains_key(WORKER_THREAD_NAME), "{threads:?}");
    assert_eq!(threads.values().sum::<u64>(), 1, "{threads:?}");
}
