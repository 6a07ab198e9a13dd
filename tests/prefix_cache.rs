//! Issue 12, prefix cache: a prompt prefix already computed (the system prompt and the start of the
//! turn, a camera frame sent again) is restored instead of prefilled, and the tokens that follow are
//! the ones a cold prefill gives — for the same prompt, and for a new command on the same frame.

mod common;

use std::ops::ControlFlow;

use candle_core::Tensor;
use common::{fixture, reference, tiny_omni};
use echovla::pipeline::prefix_cache::PrefixCache;
use echovla::pipeline::request::{read_conversation_media, Conversation, RequestOptions};
use echovla::pipeline::{GenerateOptions, GenerateOutput, Pipeline};
use echovla::prompt::conversation_file;

/// The image + audio + text case, optionally with another audio clip.
fn conversation(audio: Option<&str>) -> Conversation {
    let case = fixture("cases/mm_image_audio_text");
    let text = std::fs::read_to_string(case.join("conversation.json")).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    for part in json[0]["content"].as_array_mut().unwrap() {
        for key in ["image", "audio"] {
            if let Some(file) = part.get(key).and_then(|f| f.as_str()).map(str::to_string) {
                part[key] = case.join(file).to_string_lossy().into();
            }
        }
        if let (Some(audio), Some(_)) = (audio, part.get("audio")) {
            part["audio"] = fixture(audio).to_string_lossy().into();
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("conversation.json");
    std::fs::write(&path, json.to_string()).unwrap();
    read_conversation_media(conversation_file::load(&path).unwrap()).unwrap()
}

fn run(p: &Pipeline, conversation: &Conversation) -> GenerateOutput {
    let opts = RequestOptions {
        generate: GenerateOptions {
            max_new_tokens: 32,
            ignore_eos: true,
            ..Default::default()
        },
        ..Default::default()
    };
    p.run(conversation, &opts, None, |_| ControlFlow::Continue(()))
        .unwrap()
}

#[test]
fn a_repeated_prompt_is_restored_and_decodes_the_reference_tokens() {
    let p = tiny_omni();
    let conv = conversation(None);
    let cold = run(&p, &conv);
    assert_eq!(cold.timings.prefix_cached_tokens, 0);
    let warm = run(&p, &conv);
    let prompt = warm.usage.prompt_tokens;
    let cached = warm.timings.prefix_cached_tokens;
    assert!(cached > 0 && cached < prompt, "{cached} of {prompt}");
    assert_eq!(warm.generated_ids, cold.generated_ids);
    // Transformers' 32 greedy ids for this prompt (no cache there).
    let r = reference("cases/mm_image_audio_text/reference.safetensors");
    let want: Vec<i64> = r["generated_ids"]
        .flatten_all()
        .and_then(|t: Tensor| t.to_vec1::<i64>())
        .unwrap();
    let got: Vec<i64> = warm.generated_ids.iter().map(|&i| i as i64).collect();
    assert_eq!(&want[want.len() - got.len()..], &got[..]);
    let stats = p.prefix_cache.stats();
    assert_eq!((stats.lookups, stats.hits), (2, 1));
    assert_eq!(stats.hit_tokens, cached as u64);
}

#[test]
fn a_new_command_on_the_same_frame_reuses_the_frame_only() {
    let p = tiny_omni();
    let first = run(&p, &conversation(None));
    let other = conversation(Some("cases/audio_short/audio.wav"));
    let warm = run(&p, &other);
    let cached = warm.timings.prefix_cached_tokens;
    assert!(cached > 0, "the system prompt and the frame are shared");
    // The audio differs, so less than the whole prompt of the same shape is restored.
    assert!(cached < first.usage.prompt_tokens.min(warm.usage.prompt_tokens));
    let mut cold_pipeline = tiny_omni();
    cold_pipeline.prefix_cache = PrefixCache::new(0);
    let cold = run(&cold_pipeline, &other);
    assert_eq!(cold.timings.prefix_cached_tokens, 0);
    assert_eq!(warm.generated_ids, cold.generated_ids);
}
