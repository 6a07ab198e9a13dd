//! TODO(audio): augment
