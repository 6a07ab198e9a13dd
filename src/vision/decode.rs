//! TODO(vision): decode
