//! Prompts: tokenizer, chat template, conversations and placeholder expansion.

pub mod byte_level;
pub mod conversation;
pub mod conversation_file;
pub mod placeholders;
pub mod template;
pub mod text_template;
pub mod tokenizer;
