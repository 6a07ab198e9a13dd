//! Prompts: tokenizer, chat template, conversations and placeholder expansion.

pub mod conversation;
pub mod template;
pub mod tokenizer;
