//! `echovla plan`: camera image (or frames) + spoken command → streamed chain of thought → parsed plan.

use std::io::Write;
use std::ops::ControlFlow;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use super::checks::{read_ego, PlanCheckArgs};
use super::common::{load_pipeline, read_media, ModelArgs, PixelArgs, SamplingArgs};
use crate::dump::Dump;
use crate::pipeline::request::{AudioInput, PlanInputs, PlanRequest, RequestOptions};
use crate::pipeline::PlanOutput;
use crate::plan::timing::InputTimes;
use crate::prompt::conversation::PartKind;

#[derive(Debug, Args)]
pub struct PlanArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Front camera image (JPEG, PNG, WebP, BMP).
    #[arg(long, conflicts_with = "frames")]
    pub image: Option<PathBuf>,
    /// Camera frames (a clip), oldest first.
    #[arg(long, num_args = 1..)]
    pub frames: Vec<PathBuf>,
    /// Frame rate of --frames.
    #[arg(long, requires = "frames")]
    pub fps: Option<f64>,
    /// The spoken command (WAV).
    #[arg(long)]
    pub audio: Option<PathBuf>,
    /// User text (the default driving prompt when absent).
    #[arg(long)]
    pub prompt: Option<String>,
    /// System prompt (the default driving system prompt when absent).
    #[arg(long)]
    pub system: Option<String>,
    /// Order of the user turn's parts, e.g. audio,image,text.
    #[arg(long, value_delimiter = ',', value_parser = parse_kind)]
    pub order: Option<Vec<PartKind>>,
    /// Constrain the output to a grammar: `cot` (the canonical plan format). On by default for the
    /// models that ship with echovla (echovla-mini and the demo); `none` turns it off.
    #[arg(long, value_parser = ["cot", "none"])]
    pub constrain: Option<String>,
    #[command(flatten)]
    pub pixels: PixelArgs,
    #[command(flatten)]
    pub sampling: SamplingArgs,
    /// Print one JSON object (text, plan, usage, timings) instead of streaming.
    #[arg(long)]
    pub json: bool,
    /// Write the computed tensors to this safetensors file.
    #[arg(long)]
    pub dump: Option<PathBuf>,
    /// Draw the planned trajectory (bird's-eye view, speed as colour) to this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// The car's state at the frame, as JSON or a JSON file: speed_mps, acceleration_mps2,
    /// yaw_rate_rps, past_trajectory? ([{t, x, y}], t ≤ 0), navigation? ("turn left in 80 m").
    #[arg(long)]
    pub ego: Option<String>,
    /// Capture time of the camera frame (echoed in plan.timing), seconds.
    #[arg(long)]
    pub frame_timestamp_s: Option<f64>,
    /// When the command's speech ended (echoed in plan.timing), seconds.
    #[arg(long)]
    pub speech_end_timestamp_s: Option<f64>,
    #[command(flatten)]
    pub checks: PlanCheckArgs,
}

fn parse_kind(s: &str) -> Result<PartKind, String> {
    match s.trim() {
        "image" => Ok(PartKind::Image),
        "video" | "frames" => Ok(PartKind::Video),
        "audio" => Ok(PartKind::Audio),
        "text" => Ok(PartKind::Text),
        other => Err(format!(
            "unknown part {other:?} (image, video, audio, text)"
        )),
    }
}

pub fn run(args: PlanArgs) -> anyhow::Result<()> {
    let mut pipeline = load_pipeline(&args.model)?;
    pipeline.plan_checks = args.checks.config()?;
    let times = InputTimes {
        frame_timestamp_s: args.frame_timestamp_s,
        speech_end_timestamp_s: args.speech_end_timestamp_s,
    }
    .validate()
    .map_err(anyhow::Error::msg)?;
    let constrain_cot = args.constrain.as_deref().map(|c| c == "cot");
    let req = PlanRequest {
        image: args.image.as_deref().map(read_media).transpose()?,
        frames: args
            .frames
            .iter()
            .map(|f| read_media(f))
            .collect::<anyhow::Result<_>>()?,
        fps: args.fps,
        audio: args
            .audio
            .as_deref()
            .map(read_media)
            .transpose()?
            .map(AudioInput::Wav),
        prompt: args.prompt.clone(),
        system: args.system.clone(),
        order: args.order.clone(),
        options: RequestOptions {
            constrain_cot,
            ..args.pixels.options(args.sampling.options(512)?)
        },
        inputs: PlanInputs {
            ego: args.ego.as_deref().map(read_ego).transpose()?,
            times,
        },
    };
    let mut dump = args.dump.as_ref().map(|_| Dump::new());
    let stream = !args.json;
    let out = pipeline.plan_with_dump(&req, dump.as_mut(), |delta| {
        if stream {
            print!("{delta}");
            let _ = std::io::stdout().flush();
        }
        ControlFlow::Continue(())
    })?;
    if args.json {
        let mut value = serde_json::to_value(&out)?;
        value["model"] = serde_json::Value::String(pipeline.name.clone());
        println!("{}", serde_json::to_string_pretty(&value)?);
    } else {
        println!();
        print_summary(&out, pipeline.is_demo());
    }
    if let (Some(dump), Some(path)) = (dump, &args.dump) {
        dump.save(path)?;
    }
    if let Some(path) = &args.plot {
        let waypoints = out.plan.waypoints.as_deref().unwrap_or_default();
        crate::plan::plot::plot_plan(waypoints, &pipeline.name, path)
            .with_context(|| format!("drawing {}", path.display()))?;
    }
    Ok(())
}

fn print_summary(out: &PlanOutput, demo: bool) {
    let plan = &out.plan;
    println!(
        "--- plan{}",
        if demo {
            " (demo model: random weights)"
        } else {
            ""
        }
    );
    if let Some(e) = &plan.emotion {
        print!("emotion: {e:?}");
        if let Some(a) = plan.arousal {
            print!(" (model arousal {a:.2})");
        }
        println!();
    }
    if let Some(report) = &plan.acoustic_arousal {
        println!(
            "acoustic arousal: {:.2} (rms {:.3}, f0 {:.0} Hz, tempo {:.0} BPM, centroid {:.0} Hz)",
            report.arousal,
            report.rms_energy,
            report.f0_hz,
            report.tempo_bpm,
            report.spectral_centroid_hz
        );
    }
    if let Some(m) = &plan.meta_action {
        println!("meta action: {m}");
    }
    match (&plan.waypoints, &plan.error) {
        (Some(w), _) if !w.is_empty() => {
            for p in w {
                println!("  t={:.1}s  x={:+.2}  y={:+.2}", p.t, p.x, p.y);
            }
        }
        (_, Some(e)) => println!("no trajectory: {e}"),
        _ => println!("no trajectory"),
    }
    if let Some(checks) = &plan.checks {
        println!("kinematics: {}", checks.summary());
    }
    if let Some(clamped) = &plan.clamped {
        println!("clamped trajectory ({}):", clamped.checks.summary());
        for p in &clamped.waypoints {
            println!("  t={:.1}s  x={:+.2}  y={:+.2}", p.t, p.x, p.y);
        }
    }
    for w in &plan.warnings {
        println!("warning: {w}");
    }
    println!(
        "{} prompt + {} generated tokens, ttft {:.0} ms, {:.1} tok/s",
        out.generation.usage.prompt_tokens,
        out.generation.usage.completion_tokens,
        out.generation.timings.ttft_ms,
        out.generation.timings.decode_tokens_per_s
    );
}
