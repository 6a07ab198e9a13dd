//! The session against the one-shot path on the tiny fixture model: same ids, same text, same plan,
//! logits within float noise — and where the log-mel clamp makes a difference, that it is the clamp.

use std::ops::ControlFlow;
use std::path::PathBuf;
use std::sync::Arc;

use candle_core::Device;

use super::*;
use crate::audio::wav::{decode_wav_bytes, AudioLimits};
use crate::dump::Dump;
use crate::pipeline::GenerateOptions;
use crate::tensor_util::rel_l2_slice;

fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

fn tiny() -> Pipeline {
    let dir = fixture("models/tiny-omni");
    Pipeline::load(&dir.to_string_lossy(), &Device::Cpu, &Default::default())
        .expect("the tiny fixture model loads")
}

fn media(rel: &str) -> EncodedMedia {
    EncodedMedia {
        bytes: std::fs::read(fixture(rel)).expect("fixture file"),
        origin: rel.to_string(),
    }
}

fn options(max_new_tokens: usize) -> RequestOptions {
    RequestOptions {
        generate: GenerateOptions {
            max_new_tokens,
            ignore_eos: true,
            ..GenerateOptions::default()
        },
        ..RequestOptions::default()
    }
}

struct Case {
    image: EncodedMedia,
    audio: EncodedMedia,
    prompt: Option<String>,
    options: RequestOptions,
}

impl Case {
    fn new(audio: &str) -> Self {
        Self {
            image: media("cases/mm_image_audio_text/image.png"),
            audio: media(audio),
            prompt: None,
            options: options(24),
        }
    }

    fn clip(&self) -> AudioClip {
        decode_wav_bytes(
            &self.audio.bytes,
            &self.audio.origin,
            &AudioLimits::default(),
        )
        .expect("fixture audio decodes")
    }

    fn prefix(&self, seq: u64) -> PrefixSpec {
        PrefixSpec {
            frame: Some(SessionFrame {
                seq,
                image: Arc::new(self.image.clone()),
                timestamp_s: 0.0,
                ego: None,
            }),
            ..PrefixSpec::default()
        }
    }

    /// `Pipeline::plan` on the same inputs, with the logits after the prompt.
    fn one_shot(&self, p: &Pipeline) -> (PlanOutput, Vec<f32>) {
        let req = PlanRequest {
            image: Some(self.image.clone()),
            audio: Some(AudioInput::Wav(self.audio.clone())),
            prompt: self.prompt.clone(),
            options: self.options.clone(),
            ..PlanRequest::default()
        };
        let mut dump = Dump::new();
        let out = p
            .plan_with_dump(&req, Some(&mut dump), |_| ControlFlow::Continue(()))
            .expect("one-shot plan");
        let logits = dump.get("logits").expect("the dump has logits");
        let l = logits.dim(0).expect("2-D logits");
        let last = logits
            .narrow(0, l - 1, 1)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1())
            .expect("last row");
        (out, last)
    }

    /// The command streamed in pieces of `piece_s` seconds.
    fn streamed(
        &self,
        p: &Pipeline,
        session: &mut DrivingSession,
        seq: u64,
        piece_s: f64,
    ) -> (SessionPlan, PrefixReport) {
        let clip = self.clip();
        let spec = CommandSpec {
            input_rate_hz: clip.sample_rate_hz,
            prompt: self.prompt.clone(),
            options: self.options.clone(),
            inputs: Default::default(),
        };
        let report = session
            .start_command(p, &self.prefix(seq), spec)
            .expect("start");
        let piece = ((clip.sample_rate_hz as f64 * piece_s) as usize).max(1);
        for samples in clip.samples.chunks(piece) {
            session.push_audio(p, samples).expect("push");
        }
        let plan = session
            .finish_command(p, &mut |_| ControlFlow::Continue(()))
            .expect("finish");
        (plan, report)
    }
}

fn logits_gap(a: &[f32], b: &[f32]) -> f64 {
    rel_l2_slice(a, b)
}

fn assert_same_result(streamed: &SessionPlan, one_shot: &PlanOutput) {
    let (s, o) = (&streamed.output.generation, &one_shot.generation);
    assert_eq!(s.generated_ids, o.generated_ids, "greedy ids");
    assert_eq!(s.text, o.text);
    assert_eq!(s.usage, o.usage);
    let plan = |p: &crate::plan::Plan| serde_json::to_value(p).expect("plans serialise");
    assert_eq!(plan(&streamed.output.plan), plan(&one_shot.plan));
}

#[test]
fn streamed_command_equals_the_one_shot_plan() {
    let p = tiny();
    // 5.3 s: two full 2 s chunks arrive while "speaking", the 1.3 s tail after the end.
    let case = Case::new("cases/audio_mid/audio.wav");
    let (want, want_logits) = case.one_shot(&p);
    let mut session = DrivingSession::new(SessionConfig::default());
    let (got, report) = case.streamed(&p, &mut session, 1, 0.1);
    assert!(report.rebuilt);
    assert_same_result(&got, &want);
    let gap = logits_gap(&session.first_logits, &want_logits);
    eprintln!(
        "streamed vs one-shot logits after the prompt: rel L2 {gap:.2e}; {:?}",
        got.session
    );
    assert!(gap < 1e-5, "rel L2 {gap}");
    let stats = got.session;
    assert!(stats.positions_checked);
    assert_eq!(
        stats.rows_streamed, 100,
        "two chunks of 50 rows before the end"
    );
    assert_eq!(stats.rows_redone, 0);
    let prompt_tokens = got.output.generation.usage.prompt_tokens;
    let closing_text = prompt_tokens - stats.prefix_tokens - stats.audio_rows;
    assert_eq!(
        stats.tokens_after_end,
        stats.audio_rows - stats.rows_streamed + closing_text,
        "after the end: the tail rows and the closing text only"
    );
    assert!(got.output.plan.acoustic_arousal.is_some());
}

#[test]
fn resampled_stereo_input_streams_like_the_one_shot_path() {
    let p = tiny();
    // 44.1 kHz 24-bit stereo: down-mixed, resampled as it arrives (StreamResampler).
    let case = Case::new("cases/audio_mid_44k_stereo/audio.wav");
    let (want, want_logits) = case.one_shot(&p);
    let mut session = DrivingSession::new(SessionConfig::default());
    let (got, _) = case.streamed(&p, &mut session, 1, 0.037);
    assert_same_result(&got, &want);
    assert!(logits_gap(&session.first_logits, &want_logits) < 1e-5);
}

#[test]
fn the_prefix_is_reused_and_rewound_between_commands() {
    let p = tiny();
    let mut session = DrivingSession::new(SessionConfig::default());
    let first = Case::new("cases/audio_mid/audio.wav");
    let mut second = Case::new("cases/mm_image_audio_text/audio.wav");
    second.prompt = Some("Turn left at the next junction, then stop.".into());
    let (a, _) = first.streamed(&p, &mut session, 7, 0.25);
    let prefix_tokens = session.cached_tokens();
    assert_eq!(
        prefix_tokens, a.session.prefix_tokens,
        "rewound to the prefix"
    );
    // A cancelled generation leaves the cache at the prefix too.
    let clip = first.clip();
    let spec = CommandSpec {
        input_rate_hz: clip.sample_rate_hz,
        prompt: None,
        options: options(24),
        inputs: Default::default(),
    };
    session
        .start_command(&p, &first.prefix(7), spec)
        .expect("start");
    session.push_audio(&p, &clip.samples).expect("push");
    let mut n = 0;
    let cancelled = session
        .finish_command(&p, &mut |_| {
            n += 1;
            if n >= 2 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .expect("a cancelled generation still returns");
    assert_eq!(
        cancelled.output.generation.finish_reason,
        crate::generate::FinishReason::Cancelled
    );
    assert_eq!(session.cached_tokens(), prefix_tokens);
    let (b, report) = second.streamed(&p, &mut session, 7, 0.25);
    assert!(
        !report.rebuilt,
        "same frame, same system prompt: the prefix stays"
    );
    assert_same_result(&b, &second.one_shot(&p).0);
    assert_same_result(&a, &first.one_shot(&p).0);
    // A new frame rebuilds it.
    let (_, report) = second.streamed(&p, &mut session, 8, 0.25);
    assert!(report.rebuilt);
}

#[test]
fn the_whole_clip_clamp_explains_the_running_policy_difference() {
    let p = tiny();
    // 60 s of speech: its later, louder parts raise the log-mel maximum after early chunks were
    // encoded, so some early chunks hold values below the final floor.
    let case = Case::new("cases/audio_long/audio.wav");
    let (want, want_logits) = case.one_shot(&p);
    let mut exact = DrivingSession::new(SessionConfig::default());
    let (got, _) = case.streamed(&p, &mut exact, 1, 0.5);
    let exact_gap = logits_gap(&exact.first_logits, &want_logits);
    let mut running = DrivingSession::new(SessionConfig {
        clamp_policy: ClampPolicy::Running,
    });
    let (kept, _) = case.streamed(&p, &mut running, 1, 0.5);
    let running_gap = logits_gap(&running.first_logits, &want_logits);
    eprintln!(
        "60 s clip: exact {:?}, logits rel L2 {exact_gap:.2e}; running {:?}, logits rel L2 {running_gap:.2e}",
        got.session, kept.session
    );
    // Running keeps the chunks encoded under the running maximum: they are stale at the end.
    assert!(kept.session.chunks_stale > 0, "the clip has stale chunks");
    assert_eq!(kept.session.chunks_reencoded, 0);
    assert_eq!(kept.session.rows_redone, 0);
    // Exact re-encodes them when the maximum rises, while the audio still arrives, and re-prefills
    // from the first of them: the one-shot result, with nothing left for the end.
    assert!(got.session.chunks_refreshed > 0);
    assert!(got.session.rows_refreshed > 0);
    assert_eq!(got.session.chunks_reencoded, got.session.chunks_stale);
    assert_same_result(&got, &want);
    assert!(exact_gap < 1e-5, "exact: rel L2 {exact_gap}");
    // The only change between the two runs is the clamp of those chunks, and it moves the logits
    // far beyond the float noise of the exact path.
    assert!(
        running_gap > 10.0 * exact_gap.max(1e-7),
        "running: rel L2 {running_gap}"
    );
}

/// A 16-bit mono WAV of `samples`.
fn wav(samples: &[f32], rate: u32) -> EncodedMedia {
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate: rate,
        bits_per_sample: 16,
        sample_format: hound::SampleFormat::Int,
    };
    let mut bytes = std::io::Cursor::new(Vec::new());
    {
        let mut w = hound::WavWriter::new(&mut bytes, spec).expect("writer");
        for s in samples {
            w.write_sample((s * 32767.0) as i16).expect("write");
        }
        w.finalize().expect("finalize");
    }
    EncodedMedia {
        bytes: bytes.into_inner(),
        origin: "generated.wav".into(),
    }
}

#[test]
fn a_maximum_that_rises_in_the_last_frames_is_redone_at_the_end() {
    let p = tiny();
    // Quiet speech, then a loud burst in the last 5 ms: the frames that see it are only computed
    // at the end (they need the samples past the clip), so every early chunk goes stale there.
    let quiet = Case::new("cases/audio_mid/audio.wav").clip();
    let mut samples: Vec<f32> = quiet.samples.iter().map(|s| s * 0.05).collect();
    let n = samples.len();
    for (i, s) in samples[n - 80..].iter_mut().enumerate() {
        *s = 0.9 * (i as f32 * 0.7).sin();
    }
    let case = Case {
        audio: wav(&samples, quiet.sample_rate_hz),
        ..Case::new("cases/audio_mid/audio.wav")
    };
    let (want, want_logits) = case.one_shot(&p);
    let mut session = DrivingSession::new(SessionConfig::default());
    let (got, _) = case.streamed(&p, &mut session, 1, 0.1);
    eprintln!("late maximum: {:?}", got.session);
    assert!(got.session.chunks_stale > 0, "stale at the end");
    assert_eq!(got.session.chunks_reencoded, got.session.chunks_stale);
    assert!(
        got.session.rows_redone > 0,
        "the cache was truncated to the first stale chunk"
    );
    assert_same_result(&got, &want);
    assert!(logits_gap(&session.first_logits, &want_logits) < 1e-5);
}

#[test]
fn odd_n_window_pairs_rows_across_chunk_edges() {
    // n_window 7: chunks of 14 frames give 7 rows, so pooled pairs straddle chunk boundaries.
    let dir = fixture("models/tiny-omni");
    let text = std::fs::read_to_string(dir.join("config.json")).expect("config");
    let mut json: serde_json::Value = serde_json::from_str(&text).expect("json");
    json["thinker_config"]["audio_config"]["n_window"] = 7.into();
    let config = crate::config::ModelConfig::from_json_str(&json.to_string(), "odd n_window")
        .expect("config");
    let tokenizer =
        crate::prompt::tokenizer::Tokenizer::from_model_dir(&dir, Some(&config.thinker))
            .expect("tokenizer");
    let processors = super::super::Processors::from_model_dir(&dir).expect("processors");
    let p = Pipeline::with_random_weights("odd", &config, tokenizer, processors, 3, &Device::Cpu)
        .expect("random pipeline");
    let case = Case {
        options: options(8),
        ..Case::new("cases/mm_image_audio_text/audio.wav")
    };
    let (want, want_logits) = case.one_shot(&p);
    let mut session = DrivingSession::new(SessionConfig::default());
    // 10 ms pieces: most pushes complete no chunk, some complete one.
    let (got, _) = case.streamed(&p, &mut session, 1, 0.01);
    assert!(got.session.rows_streamed > 0);
    assert_same_result(&got, &want);
    let gap = logits_gap(&session.first_logits, &want_logits);
    assert!(gap < 1e-5, "rel L2 {gap}");
}

#[test]
fn commands_need_audio_and_an_open_command() {
    let p = tiny();
    let mut session = DrivingSession::new(SessionConfig::default());
    assert!(session.push_audio(&p, &[0.0; 160]).is_err());
    assert!(session
        .finish_command(&p, &mut |_| ControlFlow::Continue(()))
        .is_err());
    let case = Case::new("cases/mm_image_audio_text/audio.wav");
    let spec = CommandSpec {
        input_rate_hz: 16_000,
        prompt: None,
        options: options(4),
        inputs: Default::default(),
    };
    session
        .start_command(&p, &case.prefix(1), spec)
        .expect("start");
    let err = session
        .finish_command(&p, &mut |_| ControlFlow::Continue(()))
        .expect_err("no audio");
    assert!(err.to_string().contains("no audio"), "{err}");
    assert_eq!(
        session.cached_tokens(),
        session.prefix.as_ref().map_or(0, |p| p.ids.len())
    );
}
