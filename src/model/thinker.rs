//! TODO(model): thinker
