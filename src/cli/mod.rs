//! The `echovla` command line: one file per subcommand.

pub mod arousal;
pub mod audio_features;
pub mod augment;
pub mod checks;
mod common;
pub mod eval;
pub mod generate;
pub mod image_features;
pub mod inspect;
pub mod modulate;
pub mod plan;
pub mod plot;
pub mod serve;
pub mod serve_ws;

use clap::{Parser, Subcommand};

pub use common::ModelArgs;

#[derive(Debug, Parser)]
#[command(
    name = "echovla",
    version,
    about = "Inference server for a user-aware driving VLA"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Print a checkpoint's tower dimensions, parameter counts and weight memory.
    Inspect(inspect::InspectArgs),
    /// Generate text from a prompt or a multimodal conversation file.
    Generate(generate::GenerateArgs),
    /// Plan a trajectory from a camera image and a spoken command (the demo model without --model).
    /// Boxed: the largest arguments by far (every sampling, pixel and kinematic flag).
    Plan(Box<plan::PlanArgs>),
    /// Log-mel features (and, with --model, audio embeddings) of a WAV or raw PCM file.
    AudioFeatures(audio_features::AudioFeaturesArgs),
    /// Preprocess images / frames and run the vision encoder.
    ImageFeatures(image_features::ImageFeaturesArgs),
    /// The paper's acoustic arousal of a spoken command, with its four features.
    Arousal(arousal::ArousalArgs),
    /// An urgent or hesitant variant of a spoken command (same words, new tempo, pitch and energy).
    Augment(augment::AugmentArgs),
    /// Emotion-conditioned speed profile on a trajectory (JSON in, JSON out).
    Modulate(modulate::ModulateArgs),
    /// Open-loop L2 / collision evaluation, from files or through a running server.
    Eval(eval::EvalArgs),
    /// Bird's-eye-view plot of predicted vs. ground-truth trajectories (speed as colour).
    Plot(plot::PlotArgs),
    /// HTTP server: /v1/plan, OpenAI-compatible /v1/chat/completions, /metrics.
    Serve(serve::ServeArgs),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Inspect(args) => inspect::run(args),
        // The model's work on the compute pool (`threads::on_pool`); `serve` does it per step.
        Command::Generate(args) => crate::threads::on_pool(|| generate::run(args)),
        Command::Plan(args) => crate::threads::on_pool(|| plan::run(*args)),
        Command::AudioFeatures(args) => audio_features::run(args),
        Command::ImageFeatures(args) => image_features::run(args),
        Command::Arousal(args) => arousal::run(args),
        Command::Augment(args) => augment::run(args),
        Command::Modulate(args) => modulate::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Plot(args) => plot::run(args),
        Command::Serve(args) => serve::run(args),
    }
}
