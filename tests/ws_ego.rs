//! Issue 14 on `/v1/stream`, on the demo model: a frame's ego state and timestamp, a command's own
//! ego state and `command_end`'s timestamp reach the plan (`plan.ego`, `plan.timing`) and its
//! kinematic check; ego states out of range get `error` events. Every event is validated against
//! proto/ws.

mod server_support;
mod ws_support;

use std::sync::Arc;

use candle_core::Device;
use echovla::engine::PipelineBackend;
use echovla::pipeline::Pipeline;
use echovla::plan::kinematics::{InfeasiblePolicy, PlanCheckConfig};
use echovla::server::ServerConfig;
use serde_json::json;
use server_support::TestServer;
use ws_support::*;

async fn demo_server() -> TestServer {
    demo_server_with(InfeasiblePolicy::Pass).await
}

async fn demo_server_with(on_infeasible: InfeasiblePolicy) -> TestServer {
    let server = TestServer::start(ServerConfig::default(), move || {
        let mut pipeline = Pipeline::demo(&Device::Cpu).map_err(|e| e.to_string())?;
        pipeline.plan_checks = PlanCheckConfig {
            on_infeasible,
            ..PlanCheckConfig::default()
        };
        PipelineBackend::new(pipeline).map_err(|e| e.to_string())
    })
    .await;
    server.wait_ready().await;
    server
}

/// Streams a command and reads its result; `end` is the `command_end` message.
async fn run_command(
    c: &mut Client,
    id: &str,
    start: serde_json::Value,
    end: serde_json::Value,
) -> serde_json::Value {
    let (pcm, rate) = pcm_of(&fixture(SPEECH));
    let mut start = start;
    start["type"] = json!("command_start");
    start["id"] = json!(id);
    start["audio_format"] = json!("pcm_s16le");
    start["sample_rate"] = json!(rate);
    start["options"] = json!({"max_new_tokens": 512});
    c.send(start).await;
    for chunk in pcm.chunks(16_000) {
        c.send_binary(chunk.to_vec()).await;
    }
    let mut end = end;
    end["type"] = json!("command_end");
    end["id"] = json!(id);
    c.send(end).await;
    c.result_of(id).await.1
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_frames_ego_state_and_timestamps_reach_the_plan() {
    let server = demo_server().await;
    let spec = Arc::new(WsSpec::load());
    let (mut c, _) = Client::open(&server.base, spec).await;
    let frame_ego = json!({"speed_mps": 9.0, "acceleration_mps2": 0.0, "yaw_rate_rps": 0.0,
                           "past_trajectory": null, "navigation": "turn right in 40 m"});
    c.send(json!({"type": "frame", "timestamp": 12.4, "ego": frame_ego}))
        .await;
    c.send_binary(fixture(IMAGE)).await;

    let plan = run_command(&mut c, "c1", json!({}), json!({"timestamp": 13.1})).await;
    assert_eq!(plan["type"], "plan", "{plan}");
    let p = &plan["plan"];
    assert_eq!(p["ego"], frame_ego);
    assert_eq!(p["timing"]["frame_timestamp_s"], 12.4);
    assert_eq!(p["timing"]["speech_end_timestamp_s"], 13.1);
    assert!(p["timing"]["speech_duration_s"].as_f64().unwrap_or(0.0) > 0.0);
    assert_eq!(p["checks"]["initial_state"], "ego");
    assert_eq!(p["checks"]["feasible"], false, "the demo's noise: {p}");
    assert!(!p["checks"]["violations"]
        .as_array()
        .expect("a list")
        .is_empty());

    // A command's own ego state wins over its frame's; no end timestamp → null.
    let own = json!({"speed_mps": 2.5, "acceleration_mps2": -1.0, "yaw_rate_rps": 0.1,
                     "past_trajectory": null, "navigation": null});
    let plan = run_command(&mut c, "c2", json!({"ego": own}), json!({})).await;
    assert_eq!(plan["plan"]["ego"], own, "{plan}");
    assert_eq!(plan["plan"]["timing"]["frame_timestamp_s"], 12.4);
    assert_eq!(
        plan["plan"]["timing"]["speech_end_timestamp_s"],
        serde_json::Value::Null
    );
    c.close().await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn out_of_range_ego_states_get_error_events() {
    let server = demo_server().await;
    let spec = Arc::new(WsSpec::load());
    let (mut c, _) = Client::open(&server.base, spec).await;
    // Sent as text: the client-side schema check would refuse them first.
    let bad = json!({"speed_mps": 100.0, "acceleration_mps2": 0.0, "yaw_rate_rps": 0.0});
    c.send_text(json!({"type": "frame", "timestamp": 1.0, "ego": bad}).to_string())
        .await;
    let e = c.until("error").await;
    assert_eq!(e["code"], "unprocessable", "{e}");
    assert!(e.get("id").is_none());
    assert!(e["message"]
        .as_str()
        .unwrap_or_default()
        .contains("ego.speed_mps"));
    // The frame was not announced: its image is an unexpected binary message.
    c.send_binary(fixture(IMAGE)).await;
    let e = c.until("error").await;
    assert_eq!(e["code"], "unexpected_binary", "{e}");

    let start = json!({"type": "command_start", "id": "c1", "audio_format": "wav",
                       "ego": {"speed_mps": 3.0, "acceleration_mps2": 0.0, "yaw_rate_rps": 9.0}});
    c.send_text(start.to_string()).await;
    let e = c.until("error").await;
    assert_eq!(
        (e["code"].as_str(), e["id"].as_str()),
        (Some("unprocessable"), Some("c1")),
        "{e}"
    );
    assert!(e["message"]
        .as_str()
        .unwrap_or_default()
        .contains("ego.yaw_rate_rps"));

    // The session goes on: a valid command after them is planned.
    c.frame(fixture(IMAGE), 2.0).await;
    let plan = run_command(&mut c, "c2", json!({}), json!({})).await;
    assert_eq!(plan["type"], "plan", "{plan}");
    assert_eq!(plan["plan"]["checks"]["initial_state"], "rest");
    c.close().await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rejected_plan_is_an_error_event_and_the_session_goes_on() {
    let server = demo_server_with(InfeasiblePolicy::Reject).await;
    let spec = Arc::new(WsSpec::load());
    let (mut c, _) = Client::open(&server.base, spec).await;
    c.frame(fixture(IMAGE), 0.5).await;
    let e = run_command(&mut c, "c1", json!({}), json!({})).await;
    assert_eq!(
        (e["type"].as_str(), e["code"].as_str()),
        (Some("error"), Some("infeasible_plan")),
        "{e}"
    );
    assert_eq!(e["id"], "c1");
    assert!(
        e["message"]
            .as_str()
            .unwrap_or_default()
            .contains("kinematically infeasible"),
        "{e}"
    );
    c.send(json!({"type": "ping"})).await;
    assert_eq!(c.until("pong").await["type"], "pong");
    c.close().await;
    server.stop().await;
}
