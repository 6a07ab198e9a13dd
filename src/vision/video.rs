//! TODO(vision): video
