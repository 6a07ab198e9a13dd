//! TODO(plan): cot
