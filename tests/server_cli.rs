//! `echovla serve` as a process: the demo model by name (`--model demo`), and a graceful exit on a
//! real SIGTERM.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[cfg(unix)]
#[tokio::test]
async fn serve_starts_the_demo_model_and_exits_cleanly_on_sigterm() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_echovla"))
        .args([
            "serve",
            "--model",
            "demo",
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--drain-timeout-s",
            "2",
        ])
        .env("RUST_LOG", "info")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .expect("echovla starts");
    let stderr = child.stderr.take().expect("piped stderr");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let addr = loop {
        let line = rx
            .recv_timeout(Duration::from_secs(30))
            .expect("a log line");
        if let Some(rest) = line.split("addr=").nth(1) {
            break rest.split_whitespace().next().unwrap_or("").to_string();
        }
    };
    let base = format!("http://{addr}");
    let until = Instant::now() + Duration::from_secs(60);
    let ready = loop {
        match reqwest::get(format!("{base}/ready")).await {
            Ok(r) if r.status() == 200 => break r.json::<serde_json::Value>().await.expect("JSON"),
            _ if Instant::now() > until => panic!("the demo model never became ready"),
            _ => tokio::time::sleep(Duration::from_millis(50)).await,
        }
    };
    assert_eq!(ready["model"], "echovla-demo-random-weights");
    let r = reqwest::Client::new()
        .post(format!("{base}/v1/plan"))
        .json(&serde_json::json!({"prompt": "turn left", "options": {"max_new_tokens": 4}}))
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), 200);
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .expect("kill runs");
    assert!(status.success());
    let until = Instant::now() + Duration::from_secs(20);
    let exit = loop {
        if let Some(exit) = child.try_wait().expect("wait") {
            break exit;
        }
        assert!(
            Instant::now() < until,
            "the server did not exit after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(exit.success(), "exit status {exit}");
    let rest: Vec<String> = rx.try_iter().collect();
    assert!(
        rest.iter().any(|l| l.contains("SIGTERM received")),
        "{rest:?}"
    );
    assert!(
        rest.iter().any(|l| l.contains("server stopped")),
        "{rest:?}"
    );
}

#[test]
fn serve_exits_with_the_reason_when_the_model_cannot_load() {
    let out = Command::new(env!("CARGO_BIN_EXE_echovla"))
        .args([
            "serve",
            "--port",
            "0",
            "--model",
            "/nonexistent/echovla-model",
        ])
        .output()
        .expect("echovla runs");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("the model failed to load"), "{stderr}");
    assert!(stderr.contains("/nonexistent/echovla-model"), "{stderr}");
}
