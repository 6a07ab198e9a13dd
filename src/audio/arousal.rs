//! TODO(audio): arousal
