//! Turns what a client sent into a task the engine can run: every limit is checked here, before the
//! queue, so that a refusal costs no model time.

use std::time::{Duration, Instant};

use serde::Deserialize;

use super::error::ApiError;
use super::limits::Limits;
use super::media::{check_image, decode_audio};
use crate::generate::sampling::check_repetition_penalty;
use crate::generate::SamplingParams;
use crate::pipeline::request::{PlanInputs, PlanRequest, RequestOptions};
use crate::pipeline::GenerateOptions;
use crate::plan::ego::EgoState;
use crate::plan::timing::InputTimes;

/// Generation options as a client writes them (`/v1/plan`'s `options`; chat maps its fields here).
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptionsJson {
    pub max_new_tokens: Option<usize>,
    pub temperature: Option<f64>,
    pub top_k: Option<usize>,
    pub top_p: Option<f64>,
    pub repetition_penalty: Option<f64>,
    pub seed: Option<u64>,
    pub ignore_eos: Option<bool>,
    /// Enforce the canonical CoT format on the token stream.
    pub constrain_cot: Option<bool>,
    pub min_pixels: Option<usize>,
    pub max_pixels: Option<usize>,
    pub video_min_pixels: Option<usize>,
    pub video_max_pixels: Option<usize>,
    /// Frame rate of `frame` parts (plan requests only).
    pub fps: Option<f64>,
    /// Give up after this many seconds (at most the server's limit).
    pub timeout_s: Option<f64>,
}

/// Validated options plus the request's deadline.
#[derive(Debug, Clone)]
pub struct Checked {
    pub options: RequestOptions,
    pub deadline: Instant,
}

pub fn check_options(opts: &OptionsJson, limits: &Limits) -> Result<Checked, ApiError> {
    let max_new_tokens = opts
        .max_new_tokens
        .unwrap_or(limits.default_max_new_tokens.min(limits.max_new_tokens));
    if max_new_tokens == 0 || max_new_tokens > limits.max_new_tokens {
        return Err(ApiError::unprocessable(format!(
            "max_new_tokens must be in 1..={}, got {max_new_tokens}",
            limits.max_new_tokens
        )));
    }
    let repetition_penalty = match opts.repetition_penalty {
        Some(p) => check_repetition_penalty(p).map_err(ApiError::unprocessable)?,
        None => 1.0,
    };
    let sampling = SamplingParams {
        temperature: opts.temperature.unwrap_or(0.0),
        top_k: opts.top_k,
        top_p: opts.top_p,
        repetition_penalty,
        seed: opts.seed.unwrap_or(0),
    };
    sampling.validate().map_err(ApiError::unprocessable)?;
    check_pixel_bounds("", opts.min_pixels, opts.max_pixels, limits)?;
    check_pixel_bounds(
        "video_",
        opts.video_min_pixels,
        opts.video_max_pixels,
        limits,
    )?;
    if let Some(fps) = opts.fps {
        if !(fps.is_finite() && fps > 0.0) {
            return Err(ApiError::unprocessable(format!(
                "fps must be > 0, got {fps}"
            )));
        }
    }
    let timeout = match opts.timeout_s {
        None => limits.request_timeout,
        Some(s) => check_timeout(s, limits.request_timeout)?,
    };
    Ok(Checked {
        options: RequestOptions {
            generate: GenerateOptions {
                max_new_tokens,
                ignore_eos: opts.ignore_eos.unwrap_or(false),
                sampling,
            },
            constrain_cot: opts.constrain_cot,
            min_pixels: opts.min_pixels,
            max_pixels: opts.max_pixels,
            video_min_pixels: opts.video_min_pixels,
            video_max_pixels: opts.video_max_pixels,
        },
        deadline: Instant::now() + timeout,
    })
}

/// A request's `timeout_s`: finite, positive and at most the server's request timeout. Checked
/// before any conversion: `Duration::from_secs_f64` panics on values it cannot represent.
pub fn check_timeout(s: f64, max: Duration) -> Result<Duration, ApiError> {
    let max_s = max.as_secs_f64();
    if !(s.is_finite() && s > 0.0 && s <= max_s) {
        return Err(ApiError::unprocessable(format!(
            "timeout_s must be in (0, {max_s}] seconds (request_timeout), got {s}"
        )));
    }
    Ok(Duration::from_secs_f64(s))
}

/// `{prefix}min_pixels` ≤ `{prefix}max_pixels`, both positive and within the server's
/// `max_resized_pixels`, so that no option can resize an image past what the server allows.
fn check_pixel_bounds(
    prefix: &str,
    lo: Option<usize>,
    hi: Option<usize>,
    limits: &Limits,
) -> Result<(), ApiError> {
    for (name, v) in [("min_pixels", lo), ("max_pixels", hi)] {
        match v {
            Some(0) => {
                return Err(ApiError::unprocessable(format!(
                    "{prefix}{name} must be > 0"
                )))
            }
            Some(v) if v as u64 > limits.max_resized_pixels => {
                return Err(ApiError::unprocessable(format!(
                    "{prefix}{name} {v} exceeds the server's limit of {} (max_resized_pixels)",
                    limits.max_resized_pixels
                )))
            }
            _ => {}
        }
    }
    if let (Some(lo), Some(hi)) = (lo, hi) {
        if lo > hi {
            return Err(ApiError::unprocessable(format!(
                "{prefix}min_pixels {lo} exceeds {prefix}max_pixels {hi}"
            )));
        }
    }
    Ok(())
}

/// A piece of request media before checking: where it came from and its bytes.
#[derive(Debug, Clone)]
pub struct RawMedia {
    pub origin: String,
    pub bytes: Vec<u8>,
}

/// A `/v1/plan` request as parsed from multipart or JSON.
#[derive(Debug, Clone, Default)]
pub struct RawPlan {
    pub image: Option<RawMedia>,
    pub frames: Vec<RawMedia>,
    pub audio: Option<RawMedia>,
    pub prompt: Option<String>,
    pub system: Option<String>,
    pub options: OptionsJson,
    pub ego: Option<EgoState>,
    pub timing: InputTimes,
}

/// The ego state's ranges (422 outside them).
pub fn check_ego(ego: Option<EgoState>) -> Result<Option<EgoState>, ApiError> {
    ego.map(EgoState::validate)
        .transpose()
        .map_err(|e| ApiError::unprocessable(e.to_string()))
}

/// Checks a plan request; decodes its audio. CPU work: call it off the async threads.
pub fn check_plan(raw: RawPlan, limits: &Limits) -> Result<(PlanRequest, Instant), ApiError> {
    check_plan_parts(&raw)?;
    let checked = check_options(&raw.options, limits)?;
    let ego = check_ego(raw.ego)?;
    let times = raw.timing.validate().map_err(ApiError::unprocessable)?;
    if raw.image.is_some() && !raw.frames.is_empty() {
        return Err(ApiError::invalid(
            "give either `image` or `frame` parts, not both",
        ));
    }
    if raw.frames.len() > limits.max_frames {
        return Err(ApiError::too_large(format!(
            "{} frames exceed the limit of {}",
            raw.frames.len(),
            limits.max_frames
        )));
    }
    if raw.options.fps.is_some() && raw.frames.is_empty() {
        return Err(ApiError::unprocessable(
            "options.fps applies to `frame` parts only",
        ));
    }
    check_text(limits, [raw.prompt.as_deref(), raw.system.as_deref()])?;
    if raw.prompt.as_deref().is_some_and(|p| p.trim().is_empty()) {
        return Err(ApiError::unprocessable("prompt is empty"));
    }
    let image = raw
        .image
        .map(|m| check_image(&m.origin, m.bytes, limits))
        .transpose()?;
    let frames = raw
        .frames
        .into_iter()
        .map(|m| check_image(&m.origin, m.bytes, limits))
        .collect::<Result<Vec<_>, _>>()?;
    let audio = raw
        .audio
        .map(|m| decode_audio(&m.origin, &m.bytes, limits))
        .transpose()?;
    let request = PlanRequest {
        image,
        frames,
        fps: raw.options.fps,
        audio,
        prompt: raw.prompt,
        system: raw.system,
        order: None,
        options: checked.options,
        inputs: PlanInputs { ego, times },
    };
    Ok((request, checked.deadline))
}

/// What a plan is made from, before anything is decoded: a command, and a camera for a spoken one.
///
/// The command is the `audio` part (speech) or a text `prompt`. A spoken command needs the camera
/// (`image` or `frame` parts). The one documented exception is the text-only mode: a `prompt`
/// without audio may come without a camera (the model then plans from the words alone; tests and
/// ablations use it). Without these a request would be "planned" from the system prompt alone.
fn check_plan_parts(raw: &RawPlan) -> Result<(), ApiError> {
    let has_prompt = raw.prompt.as_deref().is_some_and(|p| !p.trim().is_empty());
    let has_camera = raw.image.is_some() || !raw.frames.is_empty();
    if raw.audio.is_none() && !has_prompt {
        let empty = if raw.prompt.is_some() {
            " (the prompt is empty)"
        } else {
            ""
        };
        return Err(ApiError::unprocessable(format!(
            "a plan needs a command: an `audio` part (the spoken command) or a text `prompt`{empty}"
        )));
    }
    if raw.audio.is_some() && !has_camera {
        return Err(ApiError::unprocessable(
            "a spoken command needs the camera: an `image` or `frame` parts (only a text `prompt` \
             without audio may plan without a camera)",
        ));
    }
    Ok(())
}

/// The text of one request, all parts together, against `max_text_bytes`.
pub fn check_text<'a>(
    limits: &Limits,
    texts: impl IntoIterator<Item = Option<&'a str>>,
) -> Result<(), ApiError> {
    let total: usize = texts.into_iter().flatten().map(str::len).sum();
    if total > limits.max_text_bytes {
        return Err(ApiError::too_large(format!(
            "{total} bytes of text exceed the limit of {}",
            limits.max_text_bytes
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::server::error::ErrorKind;

    fn kind(r: Result<Checked, ApiError>) -> Option<ErrorKind> {
        r.err().map(|e| e.kind)
    }

    #[test]
    fn defaults_and_caps() {
        let limits = Limits::default();
        let ok = check_options(&OptionsJson::default(), &limits).expect("defaults are valid");
        assert_eq!(
            ok.options.generate.max_new_tokens,
            limits.default_max_new_tokens
        );
        assert!(ok.options.generate.sampling.is_greedy());
        let over = OptionsJson {
            max_new_tokens: Some(limits.max_new_tokens + 1),
            ..Default::default()
        };
        assert_eq!(
            kind(check_options(&over, &limits)),
            Some(ErrorKind::Unprocessable)
        );
        let zero = OptionsJson {
            max_new_tokens: Some(0),
            ..Default::default()
        };
        assert_eq!(
            kind(check_options(&zero, &limits)),
            Some(ErrorKind::Unprocessable)
        );
    }

    #[test]
    fn sampling_and_timeouts_are_range_checked() {
        let limits = Limits::default();
        for bad in [
            OptionsJson {
                temperature: Some(-1.0),
                ..Default::default()
            },
            OptionsJson {
                top_p: Some(1.5),
                ..Default::default()
            },
            OptionsJson {
                top_k: Some(0),
                ..Default::default()
            },
            OptionsJson {
                timeout_s: Some(0.0),
                ..Default::default()
            },
            OptionsJson {
                fps: Some(-2.0),
                ..Default::default()
            },
            OptionsJson {
                min_pixels: Some(10),
                max_pixels: Some(5),
                ..Default::default()
            },
            // Found by schemathesis: 5e-324 rounded to an f32 0 ("must be > 0, got 0"), and
            // 1.8e308 failed f32 parsing as a 400; both are outside the documented range now.
            OptionsJson {
                repetition_penalty: Some(5e-324),
                ..Default::default()
            },
            OptionsJson {
                repetition_penalty: Some(1.7976931348623155e308),
                ..Default::default()
            },
            OptionsJson {
                repetition_penalty: Some(0.0),
                ..Default::default()
            },
        ] {
            assert_eq!(
                kind(check_options(&bad, &limits)),
                Some(ErrorKind::Unprocessable),
                "{bad:?}"
            );
        }
        for bad in [1e9, 1e308, f64::INFINITY, f64::NAN, -1.0, 301.0] {
            let over = OptionsJson {
                timeout_s: Some(bad),
                ..Default::default()
            };
            assert_eq!(
                kind(check_options(&over, &limits)),
                Some(ErrorKind::Unprocessable),
                "timeout_s {bad}"
            );
        }
        let short = OptionsJson {
            timeout_s: Some(2.5),
            ..Default::default()
        };
        let d = check_options(&short, &limits).expect("valid").deadline;
        for fine in [1e-6, 1.1, 1e6] {
            let penalty = OptionsJson {
                repetition_penalty: Some(fine),
                ..Default::default()
            };
            assert!(check_options(&penalty, &limits).is_ok(), "{fine}");
        }
        assert!(d <= Instant::now() + Duration::from_secs_f64(2.5));
        for (name, opts) in [
            (
                "min_pixels",
                OptionsJson {
                    min_pixels: Some(16_777_216),
                    max_pixels: Some(16_777_216),
                    ..Default::default()
                },
            ),
            (
                "max_pixels",
                OptionsJson {
                    max_pixels: Some(usize::MAX),
                    ..Default::default()
                },
            ),
            (
                "video_min_pixels",
                OptionsJson {
                    video_min_pixels: Some(limits.max_resized_pixels as usize + 1),
                    ..Default::default()
                },
            ),
        ] {
            let e = check_options(&opts, &limits).err();
            assert!(
                e.as_ref()
                    .is_some_and(|e| e.kind == ErrorKind::Unprocessable
                        && e.message.starts_with(name)
                        && e.message.contains("max_resized_pixels")),
                "{name}: {e:?}"
            );
        }
    }

    #[test]
    fn unknown_option_fields_are_refused() {
        let e = serde_json::from_str::<OptionsJson>(r#"{"max_new_tokens": 4, "temprature": 1}"#);
        assert!(e.is_err_and(|e| e.to_string().contains("unknown field `temprature`")));
    }

    #[test]
    fn plan_requests_check_frames_and_text() {
        let limits = Limits {
            max_frames: 1,
            max_text_bytes: 8,
            ..Limits::default()
        };
        let frame = RawMedia {
            origin: "frame[0]".into(),
            bytes: vec![1, 2, 3],
        };
        let two = RawPlan {
            frames: vec![frame.clone(), frame.clone()],
            prompt: Some("go".into()),
            ..Default::default()
        };
        assert_eq!(
            check_plan(two, &limits).err().map(|e| e.kind),
            Some(ErrorKind::PayloadTooLarge)
        );
        let both = RawPlan {
            image: Some(frame.clone()),
            frames: vec![frame],
            prompt: Some("go".into()),
            ..Default::default()
        };
        assert_eq!(
            check_plan(both, &limits).err().map(|e| e.kind),
            Some(ErrorKind::InvalidRequest)
        );
        let long = RawPlan {
            prompt: Some("nine bytes".into()),
            ..Default::default()
        };
        assert_eq!(
            check_plan(long, &limits).err().map(|e| e.kind),
            Some(ErrorKind::PayloadTooLarge)
        );
        let text = RawPlan {
            prompt: Some("go".into()),
            ..Default::default()
        };
        let (req, _) = check_plan(text, &limits).expect("a text-only plan is valid");
        assert_eq!(req.prompt.as_deref(), Some("go"));
    }

    #[test]
    fn a_plan_needs_a_command_and_a_speech_command_a_camera() {
        let limits = Limits::default();
        let media = |origin: &str| RawMedia {
            origin: origin.into(),
            bytes: vec![1, 2, 3],
        };
        let refused = |raw: RawPlan| check_plan(raw, &limits).err();
        // Nothing at all, options only, a system prompt only, an image only, a blank prompt.
        for (name, raw) in [
            ("empty", RawPlan::default()),
            (
                "options only",
                RawPlan {
                    options: OptionsJson {
                        max_new_tokens: Some(4),
                        ..Default::default()
                    },
                    ..Default::default()
                },
            ),
            (
                "system only",
                RawPlan {
                    system: Some("be brief".into()),
                    ..Default::default()
                },
            ),
            (
                "image only",
                RawPlan {
                    image: Some(media("image")),
                    ..Default::default()
                },
            ),
            (
                "blank prompt",
                RawPlan {
                    prompt: Some("  ".into()),
                    ..Default::default()
                },
            ),
        ] {
            let e = refused(raw);
            assert!(
                e.as_ref()
                    .is_some_and(|e| e.kind == ErrorKind::Unprocessable
                        && e.message.contains("needs a command")),
                "{name}: {e:?}"
            );
        }
        let speech_only = RawPlan {
            audio: Some(media("audio")),
            ..Default::default()
        };
        let e = refused(speech_only);
        assert!(
            e.as_ref()
                .is_some_and(|e| e.kind == ErrorKind::Unprocessable
                    && e.message.contains("needs the camera")),
            "{e:?}"
        );
    }
}
