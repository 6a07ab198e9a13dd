//! Vision: image decoding and Qwen2-VL-style preprocessing of images and frame sequences.

pub mod decode;
pub mod preprocess;
pub mod video;
