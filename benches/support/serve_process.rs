//! `echovla serve` as a child process on loopback, for benches that measure the server alone (its
//! RSS is the child's, not the load generator's). Killed when dropped.
#![allow(dead_code)]

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub struct ServeProcess {
    pub base: String,
    child: Child,
}

impl ServeProcess {
    /// Starts `echovla serve` with `args` (plus `--host 127.0.0.1 --port <free>`) and waits for
    /// `/ready` (at most `ready_within`).
    pub async fn start(args: &[&str], ready_within: Duration) -> Result<ServeProcess, String> {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map_err(|e| format!("no free port: {e}"))?
            .port();
        let child = Command::new(env!("CARGO_BIN_EXE_echovla"))
            .arg("serve")
            .args(args)
            .args(["--host", "127.0.0.1", "--port", &port.to_string()])
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| format!("cannot start echovla serve: {e}"))?;
        let server = ServeProcess {
            base: format!("http://127.0.0.1:{port}"),
            child,
        };
        let until = Instant::now() + ready_within;
        while Instant::now() < until {
            if reqwest::get(format!("{}/ready", server.base))
                .await
                .is_ok_and(|r| r.status() == 200)
            {
                return Ok(server);
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        Err(format!("echovla serve not ready within {ready_within:?}"))
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The child's resident set (`VmRSS`), bytes; 0 when unreadable.
    pub fn rss_bytes(&self) -> u64 {
        super::rss::rss_of(&format!("/proc/{}/status", self.pid()))
    }

    pub async fn metrics(&self) -> String {
        match reqwest::get(format!("{}/metrics", self.base)).await {
            Ok(r) => r.text().await.unwrap_or_default(),
            Err(_) => String::new(),
        }
    }
}

impl Drop for ServeProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
