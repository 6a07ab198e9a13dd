//! Generation: sampling, stopping, streaming.

pub mod sampling;
