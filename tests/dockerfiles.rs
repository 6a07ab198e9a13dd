//! The two Dockerfiles (CPU: `Dockerfile`, CUDA: `deploy/docker/Dockerfile`) read as Docker would:
//! multi-stage, the right cargo features, a non-root user, a HEALTHCHECK on /health at the exposed
//! port, the model as a volume, and a command the real `echovla` parser accepts. The images are not
//! built here (no Docker, no base images); `scripts/lint-docker.sh` runs hadolint on them.

use std::path::Path;

use clap::Parser;
use echovla::cli::{Cli, Command};

/// One instruction: keyword (upper case) and its arguments, continuation lines joined.
#[derive(Debug, Clone)]
struct Instruction {
    keyword: String,
    args: String,
}

fn instructions(rel: &str) -> Vec<Instruction> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(rel);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut out = Vec::new();
    let mut pending = String::new();
    for line in text.lines() {
        let trimmed = line.trim();
        if trimmed.starts_with('#') || (trimmed.is_empty() && pending.is_empty()) {
            continue;
        }
        match trimmed.strip_suffix('\\') {
            Some(head) => {
                pending.push_str(head);
                pending.push(' ');
            }
            None => {
                pending.push_str(trimmed);
                let (keyword, args) = pending
                    .split_once(char::is_whitespace)
                    .unwrap_or((&pending, ""));
                out.push(Instruction {
                    keyword: keyword.to_ascii_uppercase(),
                    args: args.trim().to_string(),
                });
                pending.clear();
            }
        }
    }
    assert!(pending.is_empty(), "{rel}: a continuation runs off the end");
    out
}

/// The instructions of the last stage (after the last FROM).
fn final_stage(all: &[Instruction]) -> &[Instruction] {
    let last_from = all
        .iter()
        .rposition(|i| i.keyword == "FROM")
        .expect("a FROM");
    &all[last_from..]
}

fn one<'a>(stage: &'a [Instruction], keyword: &str) -> &'a Instruction {
    let found: Vec<&Instruction> = stage.iter().filter(|i| i.keyword == keyword).collect();
    assert_eq!(
        found.len(),
        1,
        "one {keyword} in the final stage: {found:?}"
    );
    found[0]
}

fn json_array(args: &str) -> Vec<String> {
    serde_json::from_str(args).unwrap_or_else(|e| panic!("{args:?} is not exec form: {e}"))
}

/// The command line the container runs (ENTRYPOINT then CMD), without the binary.
fn command_line(stage: &[Instruction]) -> Vec<String> {
    let mut argv = json_array(&one(stage, "ENTRYPOINT").args);
    if let Some(cmd) = stage.iter().find(|i| i.keyword == "CMD") {
        argv.extend(json_array(&cmd.args));
    }
    assert!(
        argv[0].ends_with("echovla"),
        "the entrypoint is echovla: {argv:?}"
    );
    argv.remove(0);
    argv
}

struct Image {
    serve: echovla::cli::serve::ServeArgs,
    volume: String,
}

fn check_image(rel: &str, cuda: bool) -> Image {
    let all = instructions(rel);
    let froms: Vec<&Instruction> = all.iter().filter(|i| i.keyword == "FROM").collect();
    assert!(froms.len() >= 2, "{rel}: a build stage and a runtime stage");
    let builds: Vec<&Instruction> = all
        .iter()
        .filter(|i| i.keyword == "RUN" && i.args.contains("cargo build"))
        .collect();
    assert_eq!(builds.len(), 1, "{rel}: one cargo build");
    assert!(builds[0].args.contains("--release"));
    assert_eq!(
        builds[0].args.contains("--features cuda"),
        cuda,
        "{rel}: {}",
        builds[0].args
    );
    if cuda {
        assert!(
            froms[0].args.contains("-devel-"),
            "{rel}: builds on a CUDA devel image"
        );
        assert!(
            froms.last().unwrap().args.contains("-runtime-"),
            "{rel}: runs on a CUDA runtime image"
        );
    }
    let stage = final_stage(&all);
    let user = &one(stage, "USER").args;
    let uid = user.split(':').next().unwrap_or("");
    assert!(
        uid != "0" && uid != "root" && !uid.is_empty(),
        "{rel}: runs as non-root, not {user:?}"
    );
    let port = one(stage, "EXPOSE").args.clone();
    let health = &one(stage, "HEALTHCHECK").args;
    assert!(
        health.contains(&format!(":{port}/health")),
        "{rel}: HEALTHCHECK probes /health on the exposed port {port}: {health}"
    );
    assert!(
        health.contains("--start-period="),
        "{rel}: a start period for the model load"
    );
    let volumes = json_array(&one(stage, "VOLUME").args);
    assert_eq!(volumes.len(), 1, "{rel}: one volume, the model's");
    let argv = command_line(stage);
    let cli = Cli::try_parse_from(std::iter::once("echovla".to_string()).chain(argv.clone()))
        .unwrap_or_else(|e| panic!("{rel}: {argv:?} is not a valid command: {e}"));
    let Command::Serve(serve) = cli.command else {
        panic!("{rel}: the container runs {argv:?}, not serve");
    };
    assert_eq!(serve.host, "0.0.0.0", "{rel}: listens on every interface");
    assert_eq!(
        serve.port.to_string(),
        port,
        "{rel}: serves the exposed port"
    );
    Image {
        serve,
        volume: volumes[0].clone(),
    }
}

#[test]
fn the_cpu_image_serves_on_the_cpu_and_takes_the_model_as_a_volume() {
    let image = check_image("Dockerfile", false);
    assert_eq!(image.serve.model.device, "cpu");
    assert_eq!(image.volume, "/model");
}

#[test]
fn the_cuda_image_builds_with_cuda_and_serves_the_mounted_model_on_the_gpu() {
    let image = check_image("deploy/docker/Dockerfile", true);
    assert_eq!(image.serve.model.device, "cuda");
    let model = image
        .serve
        .model
        .model
        .expect("the CUDA image names --model");
    assert!(
        model.starts_with(&format!("{}/", image.volume)),
        "--model {model} lies on the volume {}",
        image.volume
    );
}

#[test]
fn the_cuda_image_compiles_ptx_every_target_card_can_jit() {
    // compute_80 PTX runs on 8.0, 8.6 and 9.0; "90" would give compute_90a (9.0 only).
    let all = instructions("deploy/docker/Dockerfile");
    let cap = all
        .iter()
        .find(|i| i.keyword == "ARG" && i.args.starts_with("CUDA_COMPUTE_CAP="))
        .expect("ARG CUDA_COMPUTE_CAP");
    assert_eq!(cap.args, "CUDA_COMPUTE_CAP=80");
}
