//! `echovla inspect`: tower dimensions and parameter counts.

mod common;

use std::process::Command;

use common::fixture;

fn inspect_json(model: &std::path::Path) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_echovla"))
        .args(["inspect", "--json", "--model"])
        .arg(model)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn qwen_omni_3b_counts_match_transformers() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/qwen2.5-omni-3b");
    let r = inspect_json(&dir);
    // transformers 5.27.1: Qwen2_5OmniThinkerForConditionalGeneration(config) on the meta device,
    // state_dict numel per tower (see models/README.md).
    assert_eq!(r["params"]["text"], 3_397_103_616u64);
    assert_eq!(r["params"]["vision"], 668_684_288u64);
    assert_eq!(r["params"]["audio"], 637_676_544u64);
    assert_eq!(r["total_params"], 4_703_464_448u64);
    assert_eq!(r["memory_bytes"]["bf16"], 2 * 4_703_464_448u64);
    assert_eq!(r["text"]["layers"], 36);
    assert_eq!(r["text"]["kv_heads"], 2);
    assert_eq!(r["vision"]["out_hidden_size"], 2048);
    assert!(r["params_in_files"].is_null());
    let text = Command::new(env!("CARGO_BIN_EXE_echovla"))
        .args(["inspect", "--model"])
        .arg(&dir)
        .output()
        .unwrap();
    let text = String::from_utf8(text.stdout).unwrap();
    assert!(text.contains("36 layers") && text.contains("GiB"), "{text}");
}

#[test]
fn fixture_counts_agree_with_their_files() {
    for model in ["tiny-omni", "tiny-thinker"] {
        let r = inspect_json(&fixture(&format!("models/{model}")));
        assert_eq!(r["params"], r["params_in_files"], "{model}");
        assert!(r["params"]["audio"].as_u64().unwrap() > 0);
    }
    let r = inspect_json(&fixture("models/tiny-thinker"));
    assert_eq!(r["tied_embeddings"], true);
}
