//! The host side of a request, apart from the model (as TGI's `validation.rs`, mistral.rs's
//! `inputs_processor`): media decoded and preprocessed ([`media::prepare`]: image decode, resize
//! and patchify; audio decode, resampling, log-mel), the chat template rendered and tokenized,
//! placeholders expanded, TMRoPE positions, media digests and prefix-cache cuts computed, and the
//! token budget checked. The server runs it in the request's validation stage, on tokio's blocking
//! pool, so that the model's worker thread receives a [`PreparedRequest`] and only runs the encoders
//! and the decoder; the CLI runs it on its own thread before the model.
//!
//! Shared as an `Arc` by the [`Pipeline`](super::Pipeline) and the server; nothing in it changes
//! once it is shared.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use super::media::{self, Processors, RequestLimits};
use super::plan::{origin, plan_conversation};
use super::prefix_cache::{prefix_cuts, MediaDigests};
use super::prepared::{Finish, PreparedPrompt, PreparedRequest};
use super::request::{Conversation, PlanRequest, RequestOptions};
use super::{PipelineError, Timings};
use crate::config::ThinkerConfig;
use crate::model::rope::{rope_index, RopeInputs, RopeTokens};
use crate::model::text::Positions3;
use crate::model::thinker::rope_tokens;
use crate::plan::ego::EgoState;
use crate::prompt::conversation::Message;
use crate::prompt::placeholders::{expand, PlaceholderCounts};
use crate::prompt::template;
use crate::prompt::tokenizer::Tokenizer;

/// What preparing a prompt needs: the tokenizer and chat template, the checkpoint's processors, the
/// request limits and the config's token ids and context length.
#[derive(Clone)]
pub struct Preprocessor {
    pub tokenizer: Tokenizer,
    pub processors: Processors,
    pub limits: RequestLimits,
    rope_tokens: RopeTokens,
    position_id_per_seconds: u32,
    seconds_per_chunk: u32,
    max_position_embeddings: usize,
    threads: ThreadRecord,
}

/// How many prompts each thread (by name) prepared: a diagnostic, by which the tests see that the
/// model's worker thread prepares none. Shared by clones.
#[derive(Clone, Default)]
struct ThreadRecord(Arc<Mutex<BTreeMap<String, u64>>>);

impl ThreadRecord {
    fn note_current(&self) {
        let name = std::thread::current()
            .name()
            .unwrap_or("(unnamed)")
            .to_string();
        let mut counts = self.0.lock().unwrap_or_else(|p| p.into_inner());
        *counts.entry(name).or_default() += 1;
    }
}

impl Preprocessor {
    pub fn new(tokenizer: Tokenizer, processors: Processors, config: &ThinkerConfig) -> Self {
        let rope_tokens = rope_tokens(config, tokenizer.special.vision_bos);
        Self {
            tokenizer,
            processors,
            limits: RequestLimits::default(),
            rope_tokens,
            position_id_per_seconds: config.position_id_per_seconds,
            seconds_per_chunk: config.seconds_per_chunk,
            max_position_embeddings: config.text_config.max_position_embeddings,
            threads: ThreadRecord::default(),
        }
    }

    /// A chat conversation ready for the model; its text becomes a plan checked from `ego`.
    pub fn prepare_chat(
        &self,
        conversation: &Conversation,
        options: RequestOptions,
        ego: Option<EgoState>,
    ) -> Result<PreparedRequest, PipelineError> {
        let prompt = self.prepare_prompt(conversation, &options)?;
        Ok(PreparedRequest {
            prompt,
            options,
            finish: Finish::Chat { ego },
        })
    }

    /// A driving request ready for the model: the command decoded once, so that its acoustic
    /// arousal and the model read the same samples.
    pub fn prepare_plan(&self, req: &PlanRequest) -> Result<PreparedRequest, PipelineError> {
        let start = Instant::now();
        let audio = req
            .audio
            .as_ref()
            .map(|a| media::decode_audio(a, &self.limits.audio).map(|clip| (clip, origin(a))))
            .transpose()?;
        let conversation = plan_conversation(req, audio.as_ref().map(|(clip, _)| clip.clone()))?;
        let mut prompt = self.prepare_prompt(&conversation, &req.options)?;
        prompt.start = start;
        prompt.timings.preprocess_ms = ms(start);
        Ok(PreparedRequest {
            prompt,
            options: req.options.clone(),
            finish: Finish::Plan {
                audio,
                inputs: req.inputs.clone(),
            },
        })
    }

    /// Media → template → ids with placeholders expanded → token budget → TMRoPE positions and
    /// prefix-cache cuts.
    pub fn prepare_prompt(
        &self,
        conversation: &Conversation,
        opts: &RequestOptions,
    ) -> Result<PreparedPrompt, PipelineError> {
        let start = Instant::now();
        self.note_thread();
        let media = media::prepare(conversation, &self.processors, &self.limits, opts)?;
        let ids = self.prompt_ids(conversation, &media.counts)?;
        self.check_context(ids.len(), opts.generate.max_new_tokens)?;
        let video_grids: Vec<[usize; 3]> =
            media.videos.iter().map(|v| v.input.grid_thw[0]).collect();
        let spg: Vec<f64> = media.videos.iter().map(|v| v.second_per_grid).collect();
        let audio_frames: Vec<usize> = media.audios.iter().map(|a| a.n_frames).collect();
        let image_grids = media
            .images
            .as_ref()
            .map(|i| i.grid_thw.clone())
            .unwrap_or_default();
        let (positions, rope_delta) = self.positions(
            &ids,
            &RopeInputs {
                image_grid_thw: &image_grids,
                video_grid_thw: &video_grids,
                second_per_grids: &spg,
                audio_feature_lengths: &audio_frames,
                use_audio_in_video: media.use_audio_in_video,
            },
        )?;
        let digests = MediaDigests::of(&media);
        let cuts = prefix_cuts(&ids, &self.tokenizer.special, &media, &digests);
        let timings = Timings {
            preprocess_ms: ms(start),
            ..Timings::default()
        };
        Ok(PreparedPrompt {
            ids,
            media,
            digests,
            positions,
            rope_delta,
            cuts,
            start,
            timings,
        })
    }

    /// Renders a text conversation (system message optional) through the chat template.
    pub fn text_prompt_ids(&self, messages: &[Message]) -> Result<Vec<u32>, PipelineError> {
        let text = template::render(messages, &self.tokenizer.names, true);
        Ok(self.tokenizer.encode(&text)?)
    }

    /// A conversation's ids through the chat template, each placeholder expanded to its count.
    pub(crate) fn prompt_ids(
        &self,
        conversation: &Conversation,
        counts: &PlaceholderCounts,
    ) -> Result<Vec<u32>, PipelineError> {
        let rendered = template::render(conversation, &self.tokenizer.names, true);
        let ids = self.tokenizer.encode(&rendered)?;
        Ok(expand(
            &ids,
            &self.tokenizer.special,
            counts,
            self.position_id_per_seconds,
            self.seconds_per_chunk,
        )?)
    }

    /// TMRoPE positions and `rope_deltas` of expanded ids.
    pub(crate) fn positions(
        &self,
        ids: &[u32],
        inputs: &RopeInputs,
    ) -> Result<(Positions3, i64), PipelineError> {
        Ok(rope_index(ids, &self.rope_tokens, inputs)?)
    }

    /// The token budget, as TGI's validation: the prompt after templating and placeholder expansion
    /// plus the tokens it may generate must fit the context. Checked before any encoder or decoder
    /// runs, since the KV cache and the prefill grow with it.
    pub fn check_context(
        &self,
        prompt_tokens: usize,
        max_new_tokens: usize,
    ) -> Result<(), PipelineError> {
        let context_tokens = self.context_tokens();
        if prompt_tokens.saturating_add(max_new_tokens) > context_tokens {
            return Err(PipelineError::ContextTooLong {
                prompt_tokens,
                max_new_tokens,
                context_tokens,
            });
        }
        Ok(())
    }

    /// The context a request may fill: the configured limit, at most the model's
    /// `max_position_embeddings`.
    pub fn context_tokens(&self) -> usize {
        match self.limits.max_context_tokens {
            Some(limit) => limit.min(self.max_position_embeddings),
            None => self.max_position_embeddings,
        }
    }

    /// Counts a prompt (or a session's prefix) prepared on the current thread.
    pub(crate) fn note_thread(&self) {
        self.threads.note_current();
    }

    /// The names of the threads that prepared prompts, with how many each (unnamed threads as
    /// `(unnamed)`).
    pub fn threads(&self) -> BTreeMap<String, u64> {
        self.threads
            .0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::request::{EncodedMedia, MediaInput};
    use crate::pipeline::Pipeline;
    use crate::prompt::conversation::Part;

    fn png(width: u32, height: u32) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        image::RgbImage::from_fn(width, height, |x, y| image::Rgb([x as u8, y as u8, 7]))
            .write_to(&mut out, image::ImageFormat::Png)
            .expect("in-memory PNG");
        out.into_inner()
    }

    #[test]
    fn a_prepared_prompt_records_its_thread_and_holds_what_the_model_needs() {
        let pipeline = Pipeline::demo(&candle_core::Device::Cpu).expect("demo model");
        let pre = pipeline.preprocessor.clone();
        let conversation: Conversation = vec![Message {
            role: "user".into(),
            parts: vec![
                Part::Image(MediaInput::Image(EncodedMedia {
                    bytes: png(96, 64),
                    origin: "camera".into(),
                })),
                Part::Text("turn left".into()),
            ],
        }];
        let options = RequestOptions {
            generate: crate::pipeline::GenerateOptions {
                max_new_tokens: 4,
                ..Default::default()
            },
            ..Default::default()
        };
        let worker = pre.clone();
        let prepared = std::thread::Builder::new()
            .name("validation-probe".into())
            .spawn(move || worker.prepare_chat(&conversation, options, None))
            .expect("spawn")
            .join()
            .expect("no panic")
            .expect("a valid chat");
        assert_eq!(
            pre.threads(),
            BTreeMap::from([("validation-probe".to_string(), 1)])
        );
        let special = &pre.tokenizer.special;
        let image_tokens: usize = prepared.prompt.media.counts.image_tokens.iter().sum();
        assert!(image_tokens > 0);
        assert_eq!(
            prepared
                .prompt
                .ids
                .iter()
                .filter(|&&id| id == special.image_pad)
                .count(),
            image_tokens,
            "placeholders expanded"
        );
        assert_eq!(prepared.prompt.positions.t.len(), prepared.prompt_tokens());
        assert_eq!(prepared.prompt.digests.images.len(), 1);
        assert!(!prepared.prompt.cuts.is_empty());
        // The worker's side: encoders and decoder on the prepared prompt, nothing prepared again.
        let out = pipeline
            .complete(&prepared, None, |_| std::ops::ControlFlow::Continue(()))
            .expect("generates");
        assert_eq!(out.generation.usage.prompt_tokens, prepared.prompt_tokens());
        assert_eq!(pre.threads().values().sum::<u64>(), 1);
    }

    #[test]
    fn the_token_budget_is_checked_while_preparing() {
        let mut pipeline = Pipeline::demo(&candle_core::Device::Cpu).expect("demo model");
        pipeline.set_limits(RequestLimits {
            max_context_tokens: Some(16),
            ..RequestLimits::default()
        });
        let long = vec![Message::text("user", "a".repeat(64))];
        match pipeline
            .preprocessor
            .prepare_chat(&long, RequestOptions::default(), None)
        {
            Err(PipelineError::ContextTooLong { context_tokens, .. }) => {
                assert_eq!(context_tokens, 16)
            }
            other => panic!("expected ContextTooLong, got {:?}", other.err()),
        }
    }
}
