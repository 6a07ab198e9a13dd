//! proto/openapi.yaml itself: every schema compiles, validation does reject wrong responses, and the
//! documented paths and methods are exactly what the server routes.

mod server_support;

use std::time::Duration;

use echovla::server::ServerConfig;
use serde_json::{json, Value};
use server_support::{Scripted, Spec, TestServer};

#[test]
fn every_component_schema_compiles_and_rejects_a_wrong_instance() {
    let spec = Spec::load();
    let schemas = spec.doc()["components"]["schemas"]
        .as_object()
        .expect("components.schemas");
    assert!(schemas.len() > 20);
    for name in schemas.keys() {
        // A string is valid for none of the object schemas; the call panics if a schema cannot compile.
        let errors = spec.errors_at(&format!("/components/schemas/{name}"), &json!(12345));
        let accepts_numbers = matches!(name.as_str(), "ContentPart" | "FinishReason" | "Frame");
        assert!(
            !errors.is_empty() || accepts_numbers,
            "{name} accepted a bare number"
        );
    }
    let good = json!({
        "id": "plan-1", "object": "plan", "created": 1, "model": "m", "text": "t",
        "plan": {"reasoning": "t", "frame": "x_forward_y_left", "source_frame": "x_forward_y_left", "warnings": []},
        "finish_reason": "stop",
        "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
        "timings": {"preprocess_ms": 0, "audio_encoder_ms": 0, "vision_encoder_ms": 0, "prefill_ms": 0,
                    "ttft_ms": 0, "decode_tokens_per_s": 0, "total_ms": 0}
    });
    assert!(spec
        .errors_at("/components/schemas/PlanResponse", &good)
        .is_empty());
    for broken in [
        {
            let mut b = good.clone();
            b.as_object_mut().map(|o| o.remove("plan"));
            b
        },
        {
            let mut b = good.clone();
            b["finish_reason"] = json!("done");
            b
        },
        {
            let mut b = good.clone();
            b["plan"]["waypoints"] = json!([{"t": 0.5, "x": 1.0}]);
            b
        },
        {
            let mut b = good.clone();
            b["surprise"] = json!(1);
            b
        },
        {
            let mut b = good.clone();
            b["plan"]["checks"] = json!({"feasible": false, "initial_state": "rest", "limits": {},
                "violations": [{"kind": "teleport", "step": 1, "t": 0.1, "value": 1, "limit": 1, "unit": "m/s"}]});
            b
        },
        {
            let mut b = good.clone();
            b["plan"]["ego"] = json!({"speed_mps": -1, "acceleration_mps2": 0, "yaw_rate_rps": 0});
            b
        },
    ] {
        assert!(
            !spec
                .errors_at("/components/schemas/PlanResponse", &broken)
                .is_empty(),
            "{broken}"
        );
    }
}

#[test]
fn required_lists_name_properties() {
    // Guards against YAML 1.1 readers turning bare words (y, n, on, off) into booleans.
    fn walk(v: &Value, at: &str) {
        match v {
            Value::Object(o) => {
                if let Some(Value::Array(req)) = o.get("required") {
                    for r in req {
                        assert!(r.is_string(), "{at}: required entry {r} is not a string");
                        if let Some(props) = o.get("properties").and_then(Value::as_object) {
                            assert!(
                                props.contains_key(r.as_str().unwrap_or("")),
                                "{at}: {r} not in properties"
                            );
                        }
                    }
                }
                for (k, v) in o {
                    walk(v, &format!("{at}/{k}"));
                }
            }
            Value::Array(a) => a
                .iter()
                .enumerate()
                .for_each(|(i, v)| walk(v, &format!("{at}/{i}"))),
            _ => {}
        }
    }
    walk(&Spec::load().doc()["components"], "#/components");
}

#[tokio::test]
async fn documented_routes_are_the_served_routes() {
    let spec = Spec::load();
    let server = TestServer::start(ServerConfig::default(), || {
        Ok(Scripted {
            tokens: 1,
            delay: Duration::ZERO,
        })
    })
    .await;
    server.wait_ready().await;
    let client = reqwest::Client::new();
    let paths = spec.doc()["paths"].as_object().expect("paths");
    let mut documented: Vec<&str> = paths.keys().map(String::as_str).collect();
    documented.sort();
    assert_eq!(
        documented,
        [
            "/health",
            "/metrics",
            "/ready",
            "/v1/chat/completions",
            "/v1/models",
            "/v1/plan"
        ]
    );
    for (path, ops) in paths {
        for method in ["get", "post"] {
            let req = match method {
                "get" => client.get(server.url(path)),
                _ => client.post(server.url(path)).json(&json!({})),
            };
            let status = req
                .send()
                .await
                .expect("the server answers")
                .status()
                .as_u16();
            if ops.get(method).is_some() {
                assert!(
                    status != 404 && status != 405,
                    "{method} {path} is documented but answers {status}"
                );
            } else {
                assert_eq!(
                    status, 405,
                    "{method} {path} is not documented but answers {status}"
                );
            }
        }
    }
    server.stop().await;
}
