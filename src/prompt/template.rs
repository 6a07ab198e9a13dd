//! TODO(prompt): template
