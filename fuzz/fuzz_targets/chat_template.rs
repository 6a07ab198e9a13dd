//! A conversation in transformers' message format (what `generate --conversation` and the chat API's
//! messages become) parsed, then rendered by the ChatML template. Parsing must never read a path
//! (media paths are only resolved as names here) and rendering must open with a system turn and end with the assistant's.
#![no_main]

use std::path::Path;

use echovla::prompt::conversation_file::parse;
use echovla::prompt::template::render;
use echovla::prompt::tokenizer::SpecialTokenNames;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(messages) = parse(text, Path::new("/nonexistent-base")) else {
        return;
    };
    // As the Jinja template: no messages, no system turn (only the generation prompt).
    if messages.is_empty() {
        return;
    }
    let names = SpecialTokenNames::default();
    let rendered = render(&messages, &names, true);
    // The conversation opens with a system turn and ends with the open assistant turn.
    assert!(rendered.starts_with("<|im_start|>system\n"));
    assert!(rendered.ends_with("<|im_start|>assistant\n"));
    assert!(rendered.matches(names.im_end.as_str()).count() >= messages.len());
});
