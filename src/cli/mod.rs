//! The `echovla` command line: one file per subcommand.

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "echovla", version, about = "Inference server for a user-aware driving VLA")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {}
}
