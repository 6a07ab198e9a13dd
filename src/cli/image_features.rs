//! `echovla image-features`: preprocess camera images (or a frame sequence) and, with a checkpoint,
//! run the vision encoder; prints grids and token counts, and `--dump` records the tensors under the
//! dump contract's names.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::{DType, Device};
use candle_nn::VarBuilder;

use crate::config::ModelConfig;
use crate::dump::Dump;
use crate::model::vision_encoder::VisionEncoder;
use crate::vision::{
    load_image, DecodeLimits, ImageProcessor, PixelBounds, VideoProcessor, VisionInput,
};

#[derive(Debug, clap::Args)]
pub struct ImageFeaturesArgs {
    /// Image file (JPEG, PNG, WebP, BMP); repeat for several images.
    #[arg(long = "image")]
    pub images: Vec<PathBuf>,
    /// Frames of one video clip, in time order.
    #[arg(long, num_args = 1..)]
    pub frames: Vec<PathBuf>,
    /// Frame rate of `--frames`.
    #[arg(long, default_value_t = crate::vision::video::DEFAULT_FPS)]
    pub fps: f64,
    /// Local checkpoint directory: processor settings and the vision tower's weights.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Override of the processor's minimum pixel count per image / frame.
    #[arg(long)]
    pub min_pixels: Option<usize>,
    /// Override of the processor's maximum pixel count per image / frame.
    #[arg(long)]
    pub max_pixels: Option<usize>,
    /// Write the computed tensors to this safetensors file.
    #[arg(long)]
    pub dump: Option<PathBuf>,
}

pub fn run(args: ImageFeaturesArgs) -> anyhow::Result<()> {
    if args.images.is_empty() && args.frames.is_empty() {
        bail!("give at least one --image or --frames");
    }
    let bounds = PixelBounds {
        min_pixels: args.min_pixels,
        max_pixels: args.max_pixels,
    };
    let limits = DecodeLimits::default();
    let (images, video) = match &args.model {
        Some(dir) => (
            ImageProcessor::from_model_dir(dir)?,
            VideoProcessor::from_model_dir(dir)?,
        ),
        None => (ImageProcessor::default(), VideoProcessor::default()),
    };
    let mut dump = Dump::new();
    let encoder = args.model.as_deref().map(load_encoder).transpose()?;

    if !args.images.is_empty() {
        let mut input: Option<VisionInput> = None;
        for path in &args.images {
            let image = load_image(path, &limits)?;
            let one = images.preprocess(&image, bounds, &path.display().to_string())?;
            let g = one.grid_thw[0];
            println!(
                "image {}: {}x{} -> {}x{}, image_grid_thw {:?}, {} tokens",
                path.display(),
                image.width(),
                image.height(),
                g[2] * images.patch_size(),
                g[1] * images.patch_size(),
                g,
                one.token_counts(images.merge_size())[0]
            );
            match &mut input {
                Some(all) => all.append(one),
                None => input = Some(one),
            }
        }
        let input = input.expect("at least one image was processed");
        record(
            &mut dump,
            &input,
            encoder.as_ref(),
            "pixel_values",
            "image_grid_thw",
            "image_embeds",
        )?;
    }

    if !args.frames.is_empty() {
        let frames = args
            .frames
            .iter()
            .map(|p| load_image(p, &limits))
            .collect::<Result<Vec<_>, _>>()?;
        let clip = video.preprocess(&frames, args.fps, bounds, "--frames")?;
        let g = clip.input.grid_thw[0];
        println!(
            "video: {} frames at {} fps, video_grid_thw {:?}, {} tokens, second_per_grid {}, step times {:?} s",
            frames.len(),
            args.fps,
            g,
            clip.input.token_counts(video.merge_size())[0],
            clip.second_per_grid,
            clip.temporal_step_times_s()
        );
        record(
            &mut dump,
            &clip.input,
            encoder.as_ref(),
            "pixel_values_videos",
            "video_grid_thw",
            "video_embeds",
        )?;
    }

    if let Some(path) = &args.dump {
        dump.save(path)?;
        println!("dump: {} ({})", path.display(), dump.names().join(", "));
    }
    Ok(())
}

fn record(
    dump: &mut Dump,
    input: &VisionInput,
    encoder: Option<&VisionEncoder>,
    pixels_name: &str,
    grid_name: &str,
    embeds_name: &str,
) -> anyhow::Result<()> {
    let pixel_values = input.to_tensor(&Device::Cpu)?;
    dump.put_f32(pixels_name, &pixel_values)?;
    dump.put_i64(grid_name, &input.grid_thw_i64(), &[input.grid_thw.len(), 3])?;
    if let Some(encoder) = encoder {
        let started = std::time::Instant::now();
        let embeds = encoder.forward(&pixel_values, &input.grid_thw)?;
        println!(
            "{embeds_name}: {:?} in {:.1} ms",
            embeds.dims(),
            started.elapsed().as_secs_f64() * 1e3
        );
        dump.put_f32(embeds_name, &embeds)?;
    }
    Ok(())
}

fn load_encoder(dir: &Path) -> anyhow::Result<VisionEncoder> {
    let config = ModelConfig::from_file(&dir.join("config.json"))?;
    let shards = safetensors_files(dir)?;
    // SAFETY: the checkpoint files are memory-mapped read-only and not modified while in use.
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&shards, DType::F32, &Device::Cpu)? };
    let prefix = format!("{}visual", config.kind.weight_prefix());
    Ok(VisionEncoder::new(
        &config.thinker.vision_config,
        vb.pp(prefix),
    )?)
}

/// The shard list of `model.safetensors.index.json`, else `model.safetensors`.
fn safetensors_files(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let index = dir.join("model.safetensors.index.json");
    if index.exists() {
        let text = std::fs::read_to_string(&index)
            .with_context(|| format!("cannot read {}", index.display()))?;
        let json: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{}: invalid JSON", index.display()))?;
        let map = json
            .get("weight_map")
            .and_then(|m| m.as_object())
            .with_context(|| format!("{}: no weight_map object", index.display()))?;
        let mut files: Vec<PathBuf> = map
            .values()
            .filter_map(|v| v.as_str())
            .map(|f| dir.join(f))
            .collect();
        files.sort();
        files.dedup();
        return Ok(files);
    }
    let single = dir.join("model.safetensors");
    if single.exists() {
        return Ok(vec![single]);
    }
    bail!(
        "{}: no model.safetensors or model.safetensors.index.json",
        dir.display()
    )
}
