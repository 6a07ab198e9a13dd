//! TODO(audio): mel
