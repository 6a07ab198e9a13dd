//! TODO(model): audio_encoder
