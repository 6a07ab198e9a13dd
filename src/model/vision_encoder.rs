//! TODO(model): vision_encoder
