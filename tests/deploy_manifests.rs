//! deploy/: the rules that tie the Kubernetes manifests and the nginx config to the server they run,
//! which a schema validator cannot see (deploy/k8s/validate.sh checks the schemas). The container's
//! arguments are parsed by the real `echovla serve` parser, the grace period is compared with the
//! drain deadline they give, and the autoscaler's metric is looked for in a running server's /metrics.

mod server_support;

use std::path::Path;

use clap::Parser;
use echovla::cli::serve::ServeArgs;
use echovla::cli::{Cli, Command};
use echovla::engine::metrics::QUEUE_DEPTH;
use echovla::server::ServerConfig;
use serde_json::Value;
use server_support::TestServer;

/// What the server may take between the end of its drain and its exit (src/server/mod.rs): the
/// hard stop for connections still open after the drain (5 s) and the model worker's stop (10 s).
const SERVER_STOP_AFTER_DRAIN_S: f64 = 15.0;

fn repo_file(rel: &str) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(rel);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

/// Every YAML document of a deploy/k8s file.
fn manifests(file: &str) -> Vec<Value> {
    let text = repo_file(&format!("deploy/k8s/{file}"));
    serde_saphyr::from_multiple(&text).unwrap_or_else(|e| panic!("{file}: {e}"))
}

fn one_manifest(file: &str, kind: &str) -> Value {
    let mut docs: Vec<Value> = manifests(file)
        .into_iter()
        .filter(|d| d["kind"] == kind)
        .collect();
    assert_eq!(docs.len(), 1, "{file}: one {kind}");
    docs.remove(0)
}

fn serve_args(container: &Value) -> ServeArgs {
    let args: Vec<&str> = container["args"]
        .as_array()
        .expect("the container has args")
        .iter()
        .map(|a| a.as_str().expect("every arg is a string"))
        .collect();
    let cli = Cli::try_parse_from(std::iter::once("echovla").chain(args.iter().copied()))
        .unwrap_or_else(|e| panic!("the container's args {args:?} are not a valid command: {e}"));
    match cli.command {
        Command::Serve(serve) => serve,
        other => panic!("the container runs {other:?}, not serve"),
    }
}

fn deployment_container() -> (Value, Value, ServeArgs) {
    let deployment = one_manifest("deployment.yaml", "Deployment");
    let pod = deployment["spec"]["template"]["spec"].clone();
    let containers = pod["containers"].as_array().expect("containers").clone();
    assert_eq!(containers.len(), 1, "one container per pod");
    let serve = serve_args(&containers[0]);
    (deployment, containers[0].clone(), serve)
}

#[test]
fn the_grace_period_outlasts_the_drain_and_the_probes_hit_the_right_routes() {
    let (deployment, container, serve) = deployment_container();
    let pod = &deployment["spec"]["template"]["spec"];
    let pre_stop_s = container["lifecycle"]["preStop"]["sleep"]["seconds"]
        .as_f64()
        .unwrap_or(0.0);
    let grace_s = pod["terminationGracePeriodSeconds"]
        .as_f64()
        .expect("terminationGracePeriodSeconds is set");
    let needed_s = pre_stop_s + serve.drain_timeout_s + SERVER_STOP_AFTER_DRAIN_S;
    assert!(
        grace_s > needed_s,
        "grace {grace_s} s must exceed preStop {pre_stop_s} + drain {} + {SERVER_STOP_AFTER_DRAIN_S} s",
        serve.drain_timeout_s
    );
    assert!(
        pre_stop_s > 0.0,
        "a preStop pause lets endpoints drop the pod first"
    );

    assert_eq!(container["readinessProbe"]["httpGet"]["path"], "/ready");
    assert_eq!(container["startupProbe"]["httpGet"]["path"], "/ready");
    assert_eq!(container["livenessProbe"]["httpGet"]["path"], "/health");
    let port_name = &container["ports"][0]["name"];
    assert_eq!(
        container["ports"][0]["containerPort"].as_u64(),
        Some(u64::from(serve.port))
    );
    for probe in ["readinessProbe", "startupProbe", "livenessProbe"] {
        assert_eq!(&container[probe]["httpGet"]["port"], port_name, "{probe}");
    }
    // Probes and the Service reach the server from outside the container's loopback.
    assert_eq!(serve.host, "0.0.0.0");
}

#[test]
fn one_replica_holds_one_gpu_and_reads_the_model_from_the_volume() {
    let (deployment, container, serve) = deployment_container();
    let resources = &container["resources"];
    assert_eq!(resources["limits"]["nvidia.com/gpu"].as_u64(), Some(1));
    assert_eq!(resources["requests"]["nvidia.com/gpu"].as_u64(), Some(1));
    assert_eq!(serve.model.device, "cuda");
    assert_eq!(serve.model.dtype.as_deref(), Some("bf16"));
    let model = serve
        .model
        .model
        .as_ref()
        .expect("the container names a model");
    let mounts = container["volumeMounts"].as_array().expect("volume mounts");
    let mount = mounts
        .iter()
        .find(|m| model.starts_with(m["mountPath"].as_str().unwrap_or("?")))
        .unwrap_or_else(|| panic!("--model {model} is on no mounted volume"));
    assert_eq!(mount["readOnly"], true);
    let volumes = deployment["spec"]["template"]["spec"]["volumes"]
        .as_array()
        .expect("volumes");
    let volume = volumes
        .iter()
        .find(|v| v["name"] == mount["name"])
        .expect("the mount's volume");
    let claim = volume["persistentVolumeClaim"]["claimName"].clone();
    let pvc = one_manifest("pvc.yaml", "PersistentVolumeClaim");
    assert_eq!(pvc["metadata"]["name"], claim);
    assert_eq!(pvc["spec"]["accessModes"][0], "ReadOnlyMany");
}

#[test]
fn services_budget_and_autoscaler_select_the_deployment() {
    let (deployment, _, _) = deployment_container();
    let labels = &deployment["spec"]["template"]["metadata"]["labels"];
    let matches = |selector: &Value| {
        let selector = selector.as_object().expect("a selector map");
        !selector.is_empty() && selector.iter().all(|(k, v)| &labels[k] == v)
    };
    assert!(matches(&deployment["spec"]["selector"]["matchLabels"]));
    for service in manifests("service.yaml") {
        assert!(
            matches(&service["spec"]["selector"]),
            "{}",
            service["metadata"]["name"]
        );
    }
    let pdb = one_manifest("pdb.yaml", "PodDisruptionBudget");
    assert!(matches(&pdb["spec"]["selector"]["matchLabels"]));
    let hpa = one_manifest("hpa.yaml", "HorizontalPodAutoscaler");
    assert_eq!(hpa["spec"]["scaleTargetRef"]["kind"], "Deployment");
    assert_eq!(
        hpa["spec"]["scaleTargetRef"]["name"],
        deployment["metadata"]["name"]
    );
    // The budget leaves the autoscaler's floor able to serve during a node drain.
    let min_replicas = hpa["spec"]["minReplicas"].as_u64().expect("minReplicas");
    let max_unavailable = pdb["spec"]["maxUnavailable"]
        .as_u64()
        .expect("maxUnavailable");
    assert!(min_replicas > max_unavailable);
}

#[test]
fn the_autoscaler_metric_is_one_the_server_exports() {
    let hpa = one_manifest("hpa.yaml", "HorizontalPodAutoscaler");
    let metric = &hpa["spec"]["metrics"][0]["pods"]["metric"]["name"];
    assert_eq!(metric, QUEUE_DEPTH);
    // The adapter rule exposes the same series under the same name.
    let adapter = one_manifest("prometheus-adapter.yaml", "ConfigMap");
    let config: Value = serde_saphyr::from_str(
        adapter["data"]["config.yaml"]
            .as_str()
            .expect("the adapter config"),
    )
    .expect("the adapter config is YAML");
    let rule = &config["rules"][0];
    assert!(rule["seriesQuery"]
        .as_str()
        .is_some_and(|q| q.starts_with(&format!("{QUEUE_DEPTH}{{"))));
    assert_eq!(&rule["name"]["as"], metric);
    assert_eq!(rule["resources"]["overrides"]["pod"]["resource"], "pod");
    // A running server's /metrics has the gauge.
    let runtime = tokio::runtime::Runtime::new().expect("a test runtime");
    let text = runtime.block_on(async {
        let server = TestServer::tiny(ServerConfig::default()).await;
        server.wait_ready().await;
        let text = server.metrics().await;
        server.stop().await;
        text
    });
    assert!(
        text.lines()
            .any(|l| l.starts_with(&format!("{QUEUE_DEPTH} "))),
        "{QUEUE_DEPTH} not in /metrics:\n{text}"
    );
}

/// The value of a directive inside the nginx block that starts with `block` (e.g. `location = /v1/stream`).
fn nginx_directive(conf: &str, block: &str, directive: &str) -> String {
    let start = conf
        .find(&format!("{block} {{"))
        .unwrap_or_else(|| panic!("no `{block}` block"));
    let body = &conf[start..];
    let end = body.find("\n    }").expect("the block ends");
    body[..end]
        .lines()
        .map(str::trim)
        .find_map(|l| l.strip_prefix(&format!("{directive} ")))
        .map(|v| v.trim_end_matches(';').to_string())
        .unwrap_or_else(|| panic!("no {directive} in `{block}`"))
}

fn nginx_seconds(value: &str) -> f64 {
    let digits = value.trim_end_matches('s');
    digits
        .parse()
        .unwrap_or_else(|e| panic!("{value}: not seconds: {e}"))
}

#[test]
fn the_nginx_limits_fit_the_server_defaults() {
    let conf = repo_file("deploy/nginx/echovla.conf");
    let defaults = match Cli::parse_from(["echovla", "serve"]).command {
        Command::Serve(serve) => serve,
        other => panic!("{other:?}"),
    };
    // A body the replica takes gets through the proxy.
    let body = nginx_directive(&conf, "server", "client_max_body_size");
    let mib: usize = body
        .trim_end_matches('m')
        .parse()
        .expect("client_max_body_size in MiB");
    assert!(mib * 1024 * 1024 >= defaults.max_body_bytes);
    // A whole plan may take the replica's full request timeout before its response head.
    let plan_read = nginx_directive(
        &conf,
        "location ~ ^/v1/(plan|chat/completions)$",
        "proxy_read_timeout",
    );
    assert!(nginx_seconds(&plan_read) > defaults.request_timeout_s);
    assert_eq!(
        nginx_directive(
            &conf,
            "location ~ ^/v1/(plan|chat/completions)$",
            "proxy_buffering"
        ),
        "off"
    );
    // A session idle between commands is kept alive by the replica's pings.
    let ws_read = nginx_directive(&conf, "location = /v1/stream", "proxy_read_timeout");
    assert!(nginx_seconds(&ws_read) > 2.0 * defaults.ws.ws_ping_interval_s);
    // Retrying a model route never includes `timeout`: a slow answer is not sent twice.
    let retry = nginx_directive(
        &conf,
        "location ~ ^/v1/(plan|chat/completions)$",
        "proxy_next_upstream",
    );
    assert!(retry.split_whitespace().all(|c| c != "timeout"), "{retry}");
    assert!(retry.contains("http_503"), "{retry}");
}

#[test]
fn nginx_sets_request_headers_once_for_every_location() {
    // nginx inherits proxy_set_header and add_header into a location only if the location sets
    // none of its own: one `proxy_set_header Connection ""` there would drop Host, X-Request-Id
    // and the WebSocket upgrade headers for that route, and one add_header the Retry-After.
    let conf = repo_file("deploy/nginx/echovla.conf");
    let mut in_location = false;
    for (n, line) in conf.lines().enumerate() {
        let line = line.trim();
        if line.starts_with("location ") {
            in_location = true;
        } else if line == "}" {
            in_location = false;
        } else if in_location {
            assert!(
                !line.starts_with("proxy_set_header") && !line.starts_with("add_header"),
                "echovla.conf:{}: `{line}` inside a location",
                n + 1
            );
        }
    }
    for header in ["X-Request-Id", "Upgrade", "Connection", "Host"] {
        assert!(
            conf.contains(&format!("proxy_set_header {header} ")),
            "{header}"
        );
    }
}
