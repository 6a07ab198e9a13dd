//! TODO(model): rope
