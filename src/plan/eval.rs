//! TODO(plan): eval
