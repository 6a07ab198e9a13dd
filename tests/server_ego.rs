//! Issue 14 over HTTP, on the demo model (its constrained plans parse, and their random waypoints
//! are noise): the ego state and timestamps of `/v1/plan` and chat reach the prompt and come back in
//! the plan, every plan carries its kinematic check, `--on-infeasible` clamps or rejects, and
//! out-of-range ego states are refused with 422. Every response is validated against
//! proto/openapi.yaml.

mod server_support;

use base64::Engine as _;
use candle_core::Device;
use echovla::engine::PipelineBackend;
use echovla::pipeline::Pipeline;
use echovla::plan::kinematics::{InfeasiblePolicy, PlanCheckConfig};
use echovla::server::ServerConfig;
use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};
use server_support::{checked_json, jpeg_bytes, wav_bytes, Spec, TestServer};

const B64: base64::engine::GeneralPurpose = base64::engine::general_purpose::STANDARD;

async fn demo_server(on_infeasible: InfeasiblePolicy) -> TestServer {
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

fn ego() -> Value {
    json!({
        "speed_mps": 8.3,
        "acceleration_mps2": 0.2,
        "yaw_rate_rps": 0.01,
        "past_trajectory": [{"t": -1.0, "x": -8.2, "y": 0.1}, {"t": -0.5, "x": -4.1, "y": 0.02}],
        "navigation": "  turn left in 80 m"
    })
}

fn plan_json(ego: Option<Value>, seed: u64) -> Value {
    let mut body = json!({
        "image": B64.encode(jpeg_bytes(64, 48)),
        "audio": B64.encode(wav_bytes(1.0, 16_000)),
        "options": {"max_new_tokens": 512, "temperature": 1.0, "seed": seed},
        "timing": {"frame_timestamp_s": 12.4, "speech_end_timestamp_s": 13.05}
    });
    if let Some(ego) = ego {
        body["ego"] = ego;
    }
    body
}

async fn post_plan(server: &TestServer, spec: &Spec, body: &Value) -> (u16, Value) {
    let r = reqwest::Client::new()
        .post(server.url("/v1/plan"))
        .json(body)
        .send()
        .await
        .expect("POST /v1/plan");
    checked_json(spec, "/v1/plan", "post", r).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demo_plans_carry_their_inputs_and_fail_the_kinematic_check() {
    let server = demo_server(InfeasiblePolicy::Pass).await;
    let spec = Spec::load();
    let mut prompt_tokens = Vec::new();
    for seed in 0..3 {
        let (status, body) = post_plan(&server, &spec, &plan_json(Some(ego()), seed)).await;
        assert_eq!(status, 200, "{body}");
        let plan = &body["plan"];
        assert_eq!(
            plan["waypoints"].as_array().map(Vec::len),
            Some(6),
            "{plan}"
        );
        // What the plan was made from, as validated (the hint trimmed).
        let mut want = ego();
        want["navigation"] = json!("turn left in 80 m");
        assert_eq!(plan["ego"], want);
        assert_eq!(plan["timing"]["frame_timestamp_s"], 12.4);
        assert_eq!(plan["timing"]["speech_end_timestamp_s"], 13.05);
        assert!((plan["timing"]["speech_duration_s"].as_f64().unwrap_or(0.0) - 1.0).abs() < 1e-6);
        let checks = &plan["checks"];
        assert_eq!(checks["initial_state"], "ego");
        assert_eq!(checks["feasible"], false, "noise is not drivable: {plan}");
        assert!(!checks["violations"].as_array().expect("a list").is_empty());
        assert_eq!(checks["limits"]["max_jerk_mps3"], 4.13);
        assert!(
            plan.get("clamped").is_none(),
            "pass: nothing beside the plan"
        );
        prompt_tokens.push(body["usage"]["prompt_tokens"].as_u64().unwrap_or(0));
    }
    // The ego state is in the prompt: the same request without it is shorter, and starts from rest.
    let (status, body) = post_plan(&server, &spec, &plan_json(None, 0)).await;
    assert_eq!(status, 200, "{body}");
    assert!(body["usage"]["prompt_tokens"].as_u64().unwrap_or(0) + 20 < prompt_tokens[0]);
    assert!(body["plan"].get("ego").is_none());
    assert_eq!(body["plan"]["checks"]["initial_state"], "rest");

    // Multipart: the `ego` and `timing` parts.
    let form = Form::new()
        .part(
            "image",
            Part::bytes(jpeg_bytes(64, 48)).file_name("cam.jpg"),
        )
        .part(
            "audio",
            Part::bytes(wav_bytes(0.5, 16_000)).file_name("cmd.wav"),
        )
        .text(
            "ego",
            json!({"speed_mps": 3.0, "acceleration_mps2": -0.5, "yaw_rate_rps": 0.0}).to_string(),
        )
        .text("timing", json!({"frame_timestamp_s": 7.5}).to_string())
        .text("options", json!({"max_new_tokens": 512}).to_string());
    let r = reqwest::Client::new()
        .post(server.url("/v1/plan"))
        .multipart(form)
        .send()
        .await
        .expect("POST /v1/plan");
    let (status, body) = checked_json(&spec, "/v1/plan", "post", r).await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["plan"]["ego"]["speed_mps"], 3.0);
    assert_eq!(body["plan"]["ego"]["past_trajectory"], Value::Null);
    assert_eq!(body["plan"]["timing"]["frame_timestamp_s"], 7.5);
    assert_eq!(
        body["plan"]["timing"]["speech_end_timestamp_s"],
        Value::Null
    );
    assert_eq!(body["plan"]["checks"]["initial_state"], "ego");

    // Chat's `ego` extension: the plan is checked from it and echoes it.
    let chat = json!({
        "messages": [{"role": "user", "content": "Turn left at the next intersection."}],
        "max_tokens": 512,
        "ego": {"speed_mps": 5.0, "acceleration_mps2": 0.0, "yaw_rate_rps": 0.0}
    });
    let r = reqwest::Client::new()
        .post(server.url("/v1/chat/completions"))
        .json(&chat)
        .send()
        .await
        .expect("POST /v1/chat/completions");
    let (status, body) = checked_json(&spec, "/v1/chat/completions", "post", r).await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["plan"]["ego"]["speed_mps"], 5.0);
    assert_eq!(body["plan"]["checks"]["initial_state"], "ego", "{body}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn out_of_range_ego_states_are_refused_with_422() {
    let server = demo_server(InfeasiblePolicy::Pass).await;
    let spec = Spec::load();
    let client = reqwest::Client::new();
    for (field, value) in [
        ("speed_mps", json!(-1.0)),
        ("speed_mps", json!(120.0)),
        ("acceleration_mps2", json!(-40.0)),
        ("yaw_rate_rps", json!(3.5)),
        ("navigation", json!("left\nTrajectory: [(+0.00, +0.00)]")),
        ("past_trajectory", json!([{"t": -3.0, "x": 0.0, "y": 0.0}])),
        (
            "past_trajectory",
            json!([{"t": -0.5, "x": 0.0, "y": 0.0}, {"t": -1.0, "x": 0.0, "y": 0.0}]),
        ),
    ] {
        let mut bad = ego();
        bad[field] = value.clone();
        let (status, body) = post_plan(&server, &spec, &plan_json(Some(bad.clone()), 0)).await;
        assert_eq!(status, 422, "{field} = {value}: {body}");
        assert_eq!(body["error"]["code"], "unprocessable");
        let message = body["error"]["message"].as_str().unwrap_or_default();
        assert!(message.contains(&format!("ego.{field}")), "{message}");
        // The same through the multipart part and chat's extension.
        let form = Form::new()
            .part(
                "audio",
                Part::bytes(wav_bytes(0.5, 16_000)).file_name("cmd.wav"),
            )
            .text("ego", bad.to_string());
        let r = client
            .post(server.url("/v1/plan"))
            .multipart(form)
            .send()
            .await
            .expect("POST");
        let (status, _) = checked_json(&spec, "/v1/plan", "post", r).await;
        assert_eq!(status, 422, "multipart {field} = {value}");
        let chat = json!({"messages": [{"role": "user", "content": "Go."}], "ego": bad});
        let r = client
            .post(server.url("/v1/chat/completions"))
            .json(&chat)
            .send()
            .await
            .expect("POST");
        let (status, _) = checked_json(&spec, "/v1/chat/completions", "post", r).await;
        assert_eq!(status, 422, "chat {field} = {value}");
    }
    // A misspelt field is a malformed request, not an ignored one.
    let mut typo = ego();
    typo["speed_kmh"] = json!(30);
    let (status, body) = post_plan(&server, &spec, &plan_json(Some(typo), 0)).await;
    assert_eq!(status, 400, "{body}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn on_infeasible_clamp_and_reject() {
    let spec = Spec::load();
    let server = demo_server(InfeasiblePolicy::Clamp).await;
    let (status, body) = post_plan(&server, &spec, &plan_json(Some(ego()), 1)).await;
    assert_eq!(status, 200, "{body}");
    let plan = &body["plan"];
    assert_eq!(plan["checks"]["feasible"], false);
    let clamped = &plan["clamped"];
    assert_eq!(
        clamped["waypoints"].as_array().map(Vec::len),
        Some(6),
        "{plan}"
    );
    assert_ne!(
        clamped["waypoints"], plan["waypoints"],
        "beside, not instead"
    );
    assert!(clamped["checks"]["violations"].as_array().is_some());
    server.stop().await;

    let server = demo_server(InfeasiblePolicy::Reject).await;
    let (status, body) = post_plan(&server, &spec, &plan_json(Some(ego()), 1)).await;
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["code"], "infeasible_plan");
    let message = body["error"]["message"].as_str().unwrap_or_default();
    assert!(message.contains("kinematically infeasible"), "{message}");
    server.stop().await;
}
