//! The `echovla` command line: one file per subcommand.

use clap::{Parser, Subcommand};

pub mod image_features;

#[derive(Debug, Parser)]
#[command(name = "echovla", version, about = "Inference server for a user-aware driving VLA")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Preprocess images / frames and run the vision encoder.
    ImageFeatures(image_features::ImageFeaturesArgs),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::ImageFeatures(args) => image_features::run(args),
    }
}
