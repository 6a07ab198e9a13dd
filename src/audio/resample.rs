//! TODO(audio): resample
