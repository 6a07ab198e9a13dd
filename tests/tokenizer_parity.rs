//! Issue 2 acceptance: with the real 151k-token Qwen2 vocabulary (Omni's special tokens), input ids of
//! driving prompts — plain and through the chat template — are identical to transformers'.

mod common;

use common::fixture;
use echovla::prompt::conversation::Message;
use echovla::prompt::template;
use echovla::prompt::tokenizer::Tokenizer;

#[test]
fn real_vocabulary_ids_match_transformers() {
    let dir = fixture("tokenizers/qwen2-real");
    let tok = Tokenizer::from_model_dir(&dir, None).unwrap();
    let reference: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("reference.json")).unwrap())
            .unwrap();
    for (name, id) in reference["special_ids"].as_object().unwrap() {
        assert_eq!(
            tok.token_to_id(name),
            Some(id.as_u64().unwrap() as u32),
            "{name}"
        );
    }
    assert_eq!(tok.special.audio_pad, 151646);
    let cases = reference["cases"].as_array().unwrap();
    assert!(cases.len() >= 10);
    for case in cases {
        let text = case["text"].as_str().unwrap();
        let want: Vec<u32> = serde_json::from_value(case["ids"].clone()).unwrap();
        assert_eq!(tok.encode(text).unwrap(), want, "plain ids of {text:?}");
        let rendered = template::render(&[Message::<()>::text("user", text)], &tok.names, true);
        assert_eq!(
            rendered,
            case["chat_text"].as_str().unwrap(),
            "template of {text:?}"
        );
        let want: Vec<u32> = serde_json::from_value(case["chat_ids"].clone()).unwrap();
        assert_eq!(tok.encode(&rendered).unwrap(), want, "chat ids of {text:?}");
    }
}
