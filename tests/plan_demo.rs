//! Issue 5: `echovla plan` on the built-in demo model, and constrained decoding that always parses.

mod common;

use std::ops::ControlFlow;
use std::process::Command;

use candle_core::Device;
use echovla::generate::SamplingParams;
use echovla::pipeline::request::{AudioInput, EncodedMedia, PlanRequest, RequestOptions};
use echovla::pipeline::{GenerateOptions, Pipeline, DEMO_MODEL_NAME};

fn example(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("models/examples")
        .join(name)
}

#[test]
fn plan_cli_on_the_demo_model_prints_a_trajectory() {
    let out = Command::new(env!("CARGO_BIN_EXE_echovla"))
        .args(["plan", "--model", "demo", "--json", "--image"])
        .arg(example("front_camera.jpg"))
        .arg("--audio")
        .arg(example("turn_left_speed_up.wav"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("RANDOM weights"));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["model"], DEMO_MODEL_NAME);
    assert_eq!(
        v["plan"]["waypoints"].as_array().map(|w| w.len()),
        Some(6),
        "{v}"
    );
    assert!(v["plan"]["acoustic_arousal"]["arousal"].is_number());
    for key in [
        "preprocess_ms",
        "audio_encoder_ms",
        "vision_encoder_ms",
        "prefill_ms",
        "ttft_ms",
        "decode_tokens_per_s",
        "total_ms",
    ] {
        assert!(v["timings"][key].is_number(), "timings.{key} missing: {v}");
    }
    assert!(v["usage"]["completion_tokens"].as_u64().unwrap() > 0);

    // Streaming form: the CoT, then the parsed plan.
    let out = Command::new(env!("CARGO_BIN_EXE_echovla"))
        .args(["plan", "--model", "demo", "--image"])
        .arg(example("front_camera.jpg"))
        .arg("--audio")
        .arg(example("turn_left_speed_up.wav"))
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("Trajectory: [") && text.contains("t=3.0s"),
        "{text}"
    );
}

#[test]
fn constrained_output_always_parses() {
    let p = Pipeline::demo(&Device::Cpu).unwrap();
    let audio = std::fs::read(example("turn_left_speed_up.wav")).unwrap();
    let mut failures = Vec::new();
    for seed in 0..200u64 {
        let req = PlanRequest {
            // Every tenth request carries the spoken command, so both prompt shapes are covered.
            audio: (seed % 10 == 0).then(|| {
                AudioInput::Wav(EncodedMedia {
                    bytes: audio.clone(),
                    origin: "command.wav".into(),
                })
            }),
            options: RequestOptions {
                generate: GenerateOptions {
                    max_new_tokens: 512,
                    ignore_eos: false,
                    sampling: SamplingParams {
                        temperature: 1.0,
                        seed,
                        ..SamplingParams::greedy()
                    },
                },
                constrain_cot: Some(true),
                ..Default::default()
            },
            ..Default::default()
        };
        let out = p.plan(&req, |_| ControlFlow::Continue(())).unwrap();
        let ok = out.plan.error.is_none()
            && out.plan.waypoints.as_ref().map(|w| w.len()) == Some(6)
            && out.plan.emotion.is_some()
            && out.plan.arousal.is_some();
        if !ok {
            failures.push((seed, out.generation.text.clone(), out.plan.error.clone()));
        }
    }
    assert!(
        failures.is_empty(),
        "{} of 200 did not parse, e.g. {:?}",
        failures.len(),
        failures.first()
    );
}

#[test]
fn unconstrained_random_output_does_not_parse() {
    // The test above could not fail if the demo produced plans by itself.
    let p = Pipeline::demo(&Device::Cpu).unwrap();
    let req = PlanRequest {
        options: RequestOptions {
            generate: GenerateOptions {
                max_new_tokens: 64,
                ignore_eos: true,
                sampling: SamplingParams {
                    temperature: 1.0,
                    seed: 1,
                    ..SamplingParams::greedy()
                },
            },
            constrain_cot: Some(false),
            ..Default::default()
        },
        ..Default::default()
    };
    let out = p.plan(&req, |_| ControlFlow::Continue(())).unwrap();
    assert!(out.plan.error.is_some(), "{}", out.generation.text);
}

#[test]
fn plan_cli_checks_the_demo_models_noisy_plans_from_the_ego_state() {
    let ego = r#"{"speed_mps": 8.0, "acceleration_mps2": 0.0, "yaw_rate_rps": 0.0, "navigation": "turn left in 80 m"}"#;
    let out = Command::new(env!("CARGO_BIN_EXE_echovla"))
        .args([
            "plan",
            "--model",
            "demo",
            "--json",
            "--on-infeasible",
            "clamp",
        ])
        .args(["--ego", ego])
        .args(["--frame-timestamp-s", "12.4", "--image"])
        .arg(example("front_camera.jpg"))
        .arg("--audio")
        .arg(example("turn_left_speed_up.wav"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let plan = &v["plan"];
    assert_eq!(plan["ego"]["navigation"], "turn left in 80 m", "{plan}");
    assert_eq!(plan["timing"]["frame_timestamp_s"], 12.4);
    let checks = &plan["checks"];
    assert_eq!(checks["initial_state"], "ego");
    assert_eq!(
        checks["feasible"], false,
        "random weights, noisy plan: {plan}"
    );
    let violations = checks["violations"].as_array().unwrap();
    assert!(!violations.is_empty());
    for v in violations {
        assert!(v["value"].as_f64().unwrap().abs() > v["limit"].as_f64().unwrap().abs());
    }
    // Clamped beside the model's trajectory, which is left as the model wrote it.
    assert_eq!(
        plan["clamped"]["waypoints"].as_array().map(Vec::len),
        Some(6)
    );
    assert_ne!(plan["clamped"]["waypoints"], plan["waypoints"]);

    // Rejected: the command fails and says why.
    let out = Command::new(env!("CARGO_BIN_EXE_echovla"))
        .args(["plan", "--model", "demo", "--on-infeasible", "reject"])
        .args(["--ego", ego, "--image"])
        .arg(example("front_camera.jpg"))
        .arg("--audio")
        .arg(example("turn_left_speed_up.wav"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("kinematically infeasible"), "{stderr}");

    // An ego state out of range is refused before the model runs.
    let out = Command::new(env!("CARGO_BIN_EXE_echovla"))
        .args([
            "plan",
            "--model",
            "demo",
            "--ego",
            r#"{"speed_mps": -3, "acceleration_mps2": 0, "yaw_rate_rps": 0}"#,
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("ego.speed_mps"));
}
