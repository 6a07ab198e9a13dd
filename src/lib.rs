//! echovla: inference server for a user-aware driving VLA (EchoVLA on Qwen2.5-Omni).
//!
//! Data flows one way: request → `audio`/`vision` preprocessing and `prompt` assembly → `model`
//! (encoders, TMRoPE, decoder) → `generate` (sampling, constraints, streaming) → `plan` (CoT parsing,
//! trajectory tools). `weights` and `config` load checkpoints; `cli` wires it to the command line.

pub mod audio;
pub mod cli;
pub mod config;
pub mod device;
pub mod dump;
pub mod engine;
pub mod generate;
pub mod malloc;
pub mod model;
pub mod panics;
pub mod pipeline;
pub mod plan;
pub mod prompt;
pub mod server;
pub mod tensor_util;
pub mod threads;
pub mod vision;
pub mod weights;
