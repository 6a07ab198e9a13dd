//! TODO(plan): plot
