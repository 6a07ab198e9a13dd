//! TODO(plan): modulate
