//! TODO(prompt): tokenizer
