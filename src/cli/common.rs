//! Arguments shared by the commands that load a model.

use anyhow::Context;
use candle_core::Device;
use clap::Args;

use crate::generate::SamplingParams;
use crate::weights::{parse_dtype, LoadOptions};

#[derive(Debug, Clone, Args)]
pub struct ModelArgs {
    /// Model directory, a Hugging Face repo id already in the local cache, `echovla-mini` (the
    /// bundled model, the default) or `demo` (random weights, built in memory).
    #[arg(long)]
    pub model: Option<String>,
    /// Weight dtype: f32 (CPU default), bf16 (CUDA default) or f16.
    #[arg(long)]
    pub dtype: Option<String>,
    /// Device: cpu, or cuda / cuda:N (needs the `cuda` build feature).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// PEFT LoRA adapter directory merged into the weights at load.
    #[arg(long)]
    pub lora: Option<std::path::PathBuf>,
    /// Quantize the decoder's matrices and the LM head at load: q8_0 or q4k (8- or 4.5-bit
    /// blocks). The towers and the embedding stay in floats.
    #[arg(long)]
    pub quant: Option<String>,
}

impl ModelArgs {
    pub fn device(&self) -> anyhow::Result<Device> {
        parse_device(&self.device)
    }

    pub fn load_options(&self) -> anyhow::Result<LoadOptions> {
        let dtype = self.dtype.as_deref().map(parse_dtype).transpose()?;
        let quant = self
            .quant
            .as_deref()
            .map(str::parse::<crate::model::quant::Quant>)
            .transpose()
            .context("--quant")?;
        Ok(LoadOptions {
            dtype,
            quant,
            lora: self.lora.clone(),
            progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
        })
    }
}

pub fn parse_device(s: &str) -> anyhow::Result<Device> {
    Ok(crate::device::open(s)?)
}

/// Pixel budgets after resizing (the processor config's when absent).
#[derive(Debug, Clone, Args)]
pub struct PixelArgs {
    /// Image detail: fewest pixels after resizing.
    #[arg(long)]
    pub min_pixels: Option<usize>,
    /// Image detail: most pixels after resizing (fewer tokens, lower latency).
    #[arg(long)]
    pub max_pixels: Option<usize>,
    /// Video frame detail: fewest pixels per frame after resizing.
    #[arg(long)]
    pub video_min_pixels: Option<usize>,
    /// Video frame detail: most pixels per frame after resizing.
    #[arg(long)]
    pub video_max_pixels: Option<usize>,
}

impl PixelArgs {
    /// Request options with these budgets and `generate`.
    pub fn options(
        &self,
        generate: crate::pipeline::GenerateOptions,
    ) -> crate::pipeline::request::RequestOptions {
        crate::pipeline::request::RequestOptions {
            generate,
            min_pixels: self.min_pixels,
            max_pixels: self.max_pixels,
            video_min_pixels: self.video_min_pixels,
            video_max_pixels: self.video_max_pixels,
            ..Default::default()
        }
    }
}

/// Sampling flags.
#[derive(Debug, Clone, Args)]
pub struct SamplingArgs {
    /// Greedy decoding (the default unless --temperature is given).
    #[arg(long, conflicts_with = "temperature")]
    pub greedy: bool,
    #[arg(long)]
    pub temperature: Option<f64>,
    #[arg(long)]
    pub top_k: Option<usize>,
    #[arg(long)]
    pub top_p: Option<f64>,
    #[arg(long, default_value_t = 1.0)]
    pub repetition_penalty: f32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Generated tokens at most (256 for generate, 512 for plan).
    #[arg(long)]
    pub max_new_tokens: Option<usize>,
    /// Run exactly --max-new-tokens steps, ignoring end-of-sequence tokens.
    #[arg(long)]
    pub ignore_eos: bool,
}

impl SamplingArgs {
    /// Generation options, with `default_max_new_tokens` when the flag is absent.
    pub fn options(
        &self,
        default_max_new_tokens: usize,
    ) -> anyhow::Result<crate::pipeline::GenerateOptions> {
        Ok(crate::pipeline::GenerateOptions {
            max_new_tokens: self.max_new_tokens.unwrap_or(default_max_new_tokens),
            ignore_eos: self.ignore_eos,
            sampling: self.params()?,
        })
    }

    pub fn params(&self) -> anyhow::Result<SamplingParams> {
        let p = SamplingParams {
            temperature: if self.greedy {
                0.0
            } else {
                self.temperature.unwrap_or(0.0)
            },
            top_k: self.top_k,
            top_p: self.top_p,
            repetition_penalty: self.repetition_penalty,
            seed: self.seed,
        };
        p.validate().map_err(anyhow::Error::msg)?;
        Ok(p)
    }
}

/// The model named by `--model`: a checkpoint, `demo` (random weights), or the bundled
/// `echovla-mini` when none is given.
pub fn load_pipeline(args: &ModelArgs) -> anyhow::Result<crate::pipeline::Pipeline> {
    let device = args.device()?;
    let pipeline =
        crate::pipeline::Pipeline::open(args.model.as_deref(), &device, &args.load_options()?)?;
    if pipeline.is_demo() {
        eprintln!("{}", crate::pipeline::DEMO_NOTICE);
    }
    Ok(pipeline)
}

/// Reads a file for a request, naming it in the error.
pub fn read_media(
    path: &std::path::Path,
) -> anyhow::Result<crate::pipeline::request::EncodedMedia> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(crate::pipeline::request::EncodedMedia {
        bytes,
        origin: path.display().to_string(),
    })
}
