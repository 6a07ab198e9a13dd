//! `echovla inspect --model DIR`.

use std::path::Path;

use anyhow::Context;
use clap::Args;

use crate::config::ModelConfig;
use crate::weights::inspect::Report;
use crate::weights::{resolve_model, Shards};

#[derive(Debug, Args)]
pub struct InspectArgs {
    /// Model directory (weights optional: a bare config.json is enough), or a cached HF repo id.
    #[arg(long)]
    pub model: String,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: InspectArgs) -> anyhow::Result<()> {
    let dir = resolve_model(&args.model)?;
    let report = inspect_dir(&dir)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.render());
    }
    Ok(())
}

/// Reads the config and, when weights are present, their headers.
pub fn inspect_dir(dir: &Path) -> anyhow::Result<Report> {
    let cfg = ModelConfig::from_file(&dir.join("config.json"))?;
    let has_weights = dir.join("model.safetensors").is_file()
        || dir.join("model.safetensors.index.json").is_file();
    let shards = if has_weights {
        Some(
            Shards::open(dir)
                .with_context(|| format!("reading the weights in {}", dir.display()))?,
        )
    } else {
        None
    };
    Ok(Report::new(&cfg, shards.as_ref()))
}
