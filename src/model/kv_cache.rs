//! TODO(model): kv_cache
