//! TODO(generate): sampling
