//! TODO(vision): preprocess
