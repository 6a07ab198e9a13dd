//! The `echovla` command line: one file per subcommand.

mod audio_features;
mod common;
mod generate;
mod image_features;
mod inspect;

use clap::{Parser, Subcommand};

pub use common::ModelArgs;

#[derive(Debug, Parser)]
#[command(name = "echovla", version, about = "Inference server for a user-aware driving VLA")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Print a checkpoint's tower dimensions, parameter counts and weight memory.
    Inspect(inspect::InspectArgs),
    /// Generate text from a prompt (or a multimodal conversation file).
    Generate(generate::GenerateArgs),
    /// Log-mel features (and, with --model, audio embeddings) of a WAV or raw PCM file.
    AudioFeatures(audio_features::AudioFeaturesArgs),
    /// Preprocess images / frames and run the vision encoder.
    ImageFeatures(image_features::ImageFeaturesArgs),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Inspect(args) => inspect::run(args),
        Command::Generate(args) => generate::run(args),
        Command::AudioFeatures(args) => audio_features::run(args),
        Command::ImageFeatures(args) => image_features::run(args),
    }
}
