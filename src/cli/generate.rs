//! `echovla generate`: text generation from a prompt.

use std::io::Write;
use std::ops::ControlFlow;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use super::common::{ModelArgs, SamplingArgs};
use crate::dump::Dump;
use crate::pipeline::{GenerateOptions, Pipeline};
use crate::prompt::conversation::Message;

#[derive(Debug, Args)]
pub struct GenerateArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// The user's message.
    #[arg(long)]
    pub prompt: String,
    /// System prompt (the chat template's default when absent).
    #[arg(long)]
    pub system: Option<String>,
    #[command(flatten)]
    pub sampling: SamplingArgs,
    /// Print one JSON object instead of streaming text.
    #[arg(long)]
    pub json: bool,
    /// Write the computed tensors to this safetensors file.
    #[arg(long)]
    pub dump: Option<PathBuf>,
}

pub fn run(args: GenerateArgs) -> anyhow::Result<()> {
    let model = args
        .model
        .model
        .as_deref()
        .context("--model is required for generate")?;
    let device = args.model.device()?;
    let pipeline = Pipeline::load(model, &device, &args.model.load_options()?)?;
    let mut messages = Vec::new();
    if let Some(system) = &args.system {
        messages.push(Message::text("system", system.clone()));
    }
    messages.push(Message::text("user", args.prompt.clone()));
    let ids = pipeline.text_prompt_ids(&messages)?;
    let opts = GenerateOptions {
        max_new_tokens: args.sampling.max_new_tokens,
        ignore_eos: args.sampling.ignore_eos,
        sampling: args.sampling.params()?,
    };
    let mut dump = args.dump.as_ref().map(|_| Dump::new());
    let stream = !args.json;
    let out = pipeline.generate_text(&ids, &opts, dump.as_mut(), |delta| {
        if stream {
            print!("{delta}");
            let _ = std::io::stdout().flush();
        }
        ControlFlow::Continue(())
    })?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!();
    }
    if let (Some(dump), Some(path)) = (dump, &args.dump) {
        dump.save(path)?;
    }
    Ok(())
}
