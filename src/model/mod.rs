//! The thinker of Qwen2.5-Omni: one file per tower, TMRoPE, the fused forward.

pub mod attention;
pub mod audio_encoder;
pub mod audio_stream;
pub mod decode_attention;
pub mod fast_softmax;
pub mod gemm;
pub mod kv_cache;
pub mod linear;
pub mod packed_gemm;
pub mod prompt_attention;
pub mod q4k;
pub mod q8;
pub mod quant;
pub mod rope;
pub mod row_tiles;
pub mod text;
pub mod thinker;
pub mod vision_encoder;
pub mod vision_windows;
