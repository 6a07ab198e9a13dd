//! `echovla modulate --input F --emotion urgent|hesitant [--seed N] [--no-noise] [--out F]`: the
//! paper's emotion-conditioned speed profile on a trajectory, JSON in and out (EVAL.md):
//! `{"waypoints": [[x, y], ...], "duration": T}`, first point at t = 0.

use std::io::Read;
use std::path::PathBuf;

use anyhow::Context;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::plan::modulate::modulate;
use crate::plan::Emotion;

#[derive(Debug, clap::Args)]
pub struct ModulateArgs {
    /// Input JSON file (`-` for standard input).
    #[arg(long, default_value = "-")]
    pub input: String,
    #[arg(long)]
    pub emotion: Emotion,
    /// Seed of the speed noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Noise-free mode (ε = 0).
    #[arg(long)]
    pub no_noise: bool,
    /// Output JSON file (standard output when absent).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryFile {
    pub waypoints: Vec<[f64; 2]>,
    pub duration: f64,
}

pub fn run(args: ModulateArgs) -> anyhow::Result<()> {
    let text = if args.input == "-" {
        let mut s = String::new();
        std::io::stdin()
            .read_to_string(&mut s)
            .context("reading the trajectory from standard input")?;
        s
    } else {
        std::fs::read_to_string(&args.input).with_context(|| format!("reading {}", args.input))?
    };
    let input: TrajectoryFile = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: expected {{\"waypoints\": [[x, y], ...], \"duration\": T}}",
            args.input
        )
    })?;
    let mut rng = StdRng::seed_from_u64(args.seed);
    let noise = (!args.no_noise).then_some(&mut rng);
    let source = if args.input == "-" {
        "standard input"
    } else {
        args.input.as_str()
    };
    let m = modulate(&input.waypoints, input.duration, args.emotion, noise)
        .with_context(|| format!("modulating the trajectory from {source}"))?;
    let output = TrajectoryFile {
        waypoints: m.points,
        duration: input.duration,
    };
    let json = serde_json::to_string(&output).context("serialising the trajectory")?;
    match &args.out {
        Some(path) => std::fs::write(path, json + "\n")
            .with_context(|| format!("writing {}", path.display()))?,
        None => println!("{json}"),
    }
    Ok(())
}
