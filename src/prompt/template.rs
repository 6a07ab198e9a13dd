//! The Qwen2.5-Omni chat template (ChatML), rendered in Rust exactly as the released
//! `chat_template.json` renders it: a default system message when the first message is not
//! `system`, media parts as `<|vision_bos|><|IMAGE|><|vision_eos|>` /
//! `<|audio_bos|><|AUDIO|><|audio_eos|>` / `<|vision_bos|><|VIDEO|><|vision_eos|>`, text inline with no
//! separator, and `<|im_start|>assistant\n` as the generation prompt.

use super::conversation::{Message, Part};
use super::tokenizer::SpecialTokenNames;

/// The template's system message when the conversation has none.
pub const DEFAULT_SYSTEM_PROMPT: &str = "You are a helpful assistant.";

/// The system prompt Qwen2.5-Omni expects in speech-output mode.
pub const QWEN_OMNI_SYSTEM_PROMPT: &str = "You are Qwen, a virtual human developed by the Qwen Team, \
Alibaba Group, capable of perceiving auditory and visual inputs, as well as generating text and speech.";

/// Renders `messages`; with `add_generation_prompt` the assistant turn is opened.
pub fn render<M>(
    messages: &[Message<M>],
    names: &SpecialTokenNames,
    add_generation_prompt: bool,
) -> String {
    let mut out = String::new();
    for (i, message) in messages.iter().enumerate() {
        if i == 0 && message.role != "system" {
            push_turn_start(&mut out, names, "system");
            out.push_str(DEFAULT_SYSTEM_PROMPT);
            push_turn_end(&mut out, names);
        }
        push_turn_start(&mut out, names, &message.role);
        for part in &message.parts {
            match part {
                Part::Text(text) => out.push_str(text),
                Part::Image(_) => {
                    push_block(&mut out, &names.vision_bos, &names.image, &names.vision_eos)
                }
                Part::Audio(_) => {
                    push_block(&mut out, &names.audio_bos, &names.audio, &names.audio_eos)
                }
                Part::Video(_) => {
                    push_block(&mut out, &names.vision_bos, &names.video, &names.vision_eos)
                }
            }
        }
        push_turn_end(&mut out, names);
    }
    if add_generation_prompt {
        push_turn_start(&mut out, names, "assistant");
    }
    out
}

fn push_turn_start(out: &mut String, names: &SpecialTokenNames, role: &str) {
    out.push_str(&names.im_start);
    out.push_str(role);
    out.push('\n');
}

fn push_turn_end(out: &mut String, names: &SpecialTokenNames) {
    out.push_str(&names.im_end);
    out.push('\n');
}

fn push_block(out: &mut String, bos: &str, pad: &str, eos: &str) {
    out.push_str(bos);
    out.push_str(pad);
    out.push_str(eos);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_system_and_generation_prompt() {
        let names = SpecialTokenNames::default();
        let msgs = vec![Message::<()>::text("user", "Turn left.")];
        assert_eq!(
            render(&msgs, &names, true),
            "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n\
             <|im_start|>user\nTurn left.<|im_end|>\n<|im_start|>assistant\n"
        );
    }

    #[test]
    fn media_parts_in_caller_order() {
        let names = SpecialTokenNames::default();
        let msgs = vec![
            Message::<()>::text("system", "S"),
            Message {
                role: "user".into(),
                parts: vec![
                    Part::Audio(()),
                    Part::Text("a".into()),
                    Part::Image(()),
                    Part::Video(()),
                ],
            },
        ];
        assert_eq!(
            render(&msgs, &names, false),
            "<|im_start|>system\nS<|im_end|>\n<|im_start|>user\n<|audio_bos|><|AUDIO|><|audio_eos|>a\
             <|vision_bos|><|IMAGE|><|vision_eos|><|vision_bos|><|VIDEO|><|vision_eos|><|im_end|>\n"
        );
    }
}
