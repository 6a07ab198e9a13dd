//! `echovla generate` through the binary: conversation files (audio-in-video and frames, with their
//! flags) and text prompts, `--dump` compared with transformers, and repo ids from the offline HF cache.

mod common;

use std::process::Command;

use common::{fixture, reference, rel_l2};

fn ints(t: &candle_core::Tensor) -> Vec<i64> {
    t.flatten_all().unwrap().to_vec1::<i64>().unwrap()
}

fn generate(args: &[&str], dump: &std::path::Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_echovla"))
        .arg("generate")
        .args(args)
        .args([
            "--greedy",
            "--ignore-eos",
            "--max-new-tokens",
            "32",
            "--json",
            "--dump",
        ])
        .arg(dump)
        .output()
        .unwrap()
}

fn check_dump(case: &str, dump: &std::path::Path) {
    let got = candle_core::safetensors::load(dump, &candle_core::Device::Cpu).unwrap();
    let want = reference(&format!("cases/{case}/reference.safetensors"));
    for name in ["input_ids", "position_ids", "rope_deltas", "generated_ids"] {
        assert_eq!(ints(&got[name]), ints(&want[name]), "{case}: {name}");
    }
    for name in ["audio_embeds", "video_embeds", "image_embeds", "logits"] {
        if let Some(w) = want.get(name) {
            let err = rel_l2(&got[name], w).unwrap();
            assert!(err < 1e-4, "{case}: {name} rel L2 {err:e}");
        }
    }
}

#[test]
fn conversation_files_with_their_flags() {
    let tmp = tempfile::tempdir().unwrap();
    let model = fixture("models/tiny-omni");
    let model = model.to_str().unwrap();
    let conv = fixture("cases/mm_audio_in_video/conversation.json");
    let dump = tmp.path().join("aiv.safetensors");
    let video = ["--video-min-pixels", "3136", "--video-max-pixels", "602112"];
    let mut args = vec![
        "--model",
        model,
        "--conversation",
        conv.to_str().unwrap(),
        "--use-audio-in-video",
    ];
    args.extend(video);
    let out = generate(&args, &dump);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    check_dump("mm_audio_in_video", &dump);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["usage"]["completion_tokens"], 32);
    assert!(
        json.get("plan").is_none(),
        "generate --json carries no plan"
    );

    // Without the flag the audio track is refused rather than silently mis-positioned.
    let mut args = vec!["--model", model, "--conversation", conv.to_str().unwrap()];
    args.extend(video);
    let out = generate(&args, &dump);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--use-audio-in-video"));

    let conv = fixture("cases/mm_frames_audio/conversation.json");
    let dump = tmp.path().join("frames.safetensors");
    let mut args = vec!["--model", model, "--conversation", conv.to_str().unwrap()];
    args.extend(video);
    let out = generate(&args, &dump);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    check_dump("mm_frames_audio", &dump);
}

#[test]
fn repo_id_from_the_offline_hf_cache() {
    let hub = tempfile::tempdir().unwrap();
    let snapshot = hub
        .path()
        .join("models--echovla--tiny-thinker/snapshots/0123abcd");
    std::fs::create_dir_all(&snapshot).unwrap();
    std::fs::create_dir_all(hub.path().join("models--echovla--tiny-thinker/refs")).unwrap();
    std::fs::write(
        hub.path().join("models--echovla--tiny-thinker/refs/main"),
        "0123abcd",
    )
    .unwrap();
    for entry in std::fs::read_dir(fixture("models/tiny-thinker")).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), snapshot.join(entry.file_name())).unwrap();
    }
    let dump = hub.path().join("text.safetensors");
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture("cases/text_thinker/case.json")).unwrap(),
    )
    .unwrap();
    let conv = fixture("cases/text_thinker/conversation.json");
    let out = Command::new(env!("CARGO_BIN_EXE_echovla"))
        .env("HF_HUB_CACHE", hub.path())
        .args([
            "generate",
            "--model",
            "echovla/tiny-thinker",
            "--conversation",
        ])
        .arg(&conv)
        .args([
            "--greedy",
            "--ignore-eos",
            "--max-new-tokens",
            "32",
            "--dump",
        ])
        .arg(&dump)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(meta["model"], "tiny-thinker");
    check_dump("text_thinker", &dump);
}
