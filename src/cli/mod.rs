//! The `echovla` command line: one file per subcommand.

use clap::{Parser, Subcommand};

pub mod arousal;
pub mod augment;
pub mod eval;
pub mod modulate;
pub mod plot;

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
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Arousal(args) => arousal::run(args),
        Command::Augment(args) => augment::run(args),
        Command::Modulate(args) => modulate::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Plot(args) => plot::run(args),
    }
}
