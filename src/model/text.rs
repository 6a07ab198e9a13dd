//! TODO(model): text
