//! `echovla generate`: text generation from a prompt, or from a multimodal conversation file in the
//! qwen-omni-utils message format.

use std::io::Write;
use std::ops::ControlFlow;
use std::path::PathBuf;

use clap::Args;

use super::common::{load_pipeline, ModelArgs, PixelArgs, SamplingArgs};
use crate::dump::Dump;
use crate::pipeline::request::read_conversation_media;
use crate::pipeline::GenerateOutput;
use crate::prompt::conversation::{Message, Part};
use crate::prompt::conversation_file::{self, MediaSource};

#[derive(Debug, Args)]
pub struct GenerateArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// The user's message (text-only prompt).
    #[arg(
        long,
        required_unless_present = "conversation",
        conflicts_with = "conversation"
    )]
    pub prompt: Option<String>,
    /// System prompt for --prompt (the chat template's default when absent).
    #[arg(long, requires = "prompt")]
    pub system: Option<String>,
    /// A conversation file: [{"role", "content": [parts]}], media paths relative to the file.
    #[arg(long)]
    pub conversation: Option<PathBuf>,
    /// Interleave each video's `audio_track` with its frames (audio-in-video).
    #[arg(long, requires = "conversation")]
    pub use_audio_in_video: bool,
    #[command(flatten)]
    pub pixels: PixelArgs,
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
    let pipeline = load_pipeline(&args.model)?;
    let opts = args.pixels.options(args.sampling.options(256)?);
    let mut dump = args.dump.as_ref().map(|_| Dump::new());
    let stream = !args.json;
    let on_text = |delta: &str| {
        if stream {
            print!("{delta}");
            let _ = std::io::stdout().flush();
        }
        ControlFlow::Continue(())
    };
    let out: GenerateOutput = match (&args.conversation, &args.prompt) {
        (Some(path), _) => {
            let messages = conversation_file::load(path)?;
            check_audio_in_video(&messages, args.use_audio_in_video)?;
            let conversation = read_conversation_media(messages)?;
            pipeline.run(&conversation, &opts, dump.as_mut(), on_text)?
        }
        (None, Some(prompt)) => {
            let mut messages = Vec::new();
            if let Some(system) = &args.system {
                messages.push(Message::text("system", system.clone()));
            }
            messages.push(Message::text("user", prompt.clone()));
            let ids = pipeline.text_prompt_ids(&messages)?;
            pipeline.generate_text(&ids, &opts.generate, dump.as_mut(), on_text)?
        }
        (None, None) => anyhow::bail!("give --prompt or --conversation"),
    };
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

/// The flag and the file must agree: transformers silently computes wrong positions when the
/// processor and the model disagree about audio-in-video, so a mismatch here is an error.
fn check_audio_in_video(messages: &[Message<MediaSource>], flag: bool) -> anyhow::Result<()> {
    let videos: Vec<bool> = messages
        .iter()
        .flat_map(|m| &m.parts)
        .filter_map(|p| match p {
            Part::Video(MediaSource::Video { audio_track, .. }) => Some(audio_track.is_some()),
            _ => None,
        })
        .collect();
    if flag && (videos.is_empty() || videos.iter().any(|has| !has)) {
        anyhow::bail!("--use-audio-in-video: every video part needs an \"audio_track\"");
    }
    if !flag && videos.iter().any(|&has| has) {
        anyhow::bail!("a video part has an \"audio_track\": pass --use-audio-in-video to interleave it with the frames");
    }
    Ok(())
}
