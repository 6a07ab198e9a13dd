//! One request, start to finish, on a loaded model: prompt assembly ([`Preprocessor`], host work
//! only) → encoders → prefill → decode loop → text. The engine (server) and the CLI both drive a
//! [`Pipeline`]; it knows nothing of HTTP. The server prepares prompts in its validation stage with
//! the pipeline's shared preprocessor, so the model's thread only runs the model.

mod batch;
pub mod builtin;
mod decoding;
mod demo;
pub mod driving_prompt;
mod error;
pub mod media;
mod multimodal;
mod plan;
pub mod prefix_cache;
mod prepared;
mod preprocess;
pub mod request;
pub mod session;
pub mod timings;

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use serde::Serialize;

pub use batch::{Sequence, SequenceOutput, SequenceStep};
pub use decoding::Advanced;
pub use demo::{DEMO_MODEL_NAME, DEMO_NOTICE};
pub use error::PipelineError;
pub use media::{Processors, RequestLimits};
pub use plan::{PlanOutput, DRIVING_SYSTEM_PROMPT, DRIVING_USER_PROMPT, WAYPOINT_SPACING_S};
pub use prepared::{Finish, PreparedPrompt, PreparedRequest};
pub use preprocess::Preprocessor;
pub use timings::Timings;

use decoding::DecodeState;

use crate::dump::Dump;
use crate::generate::constraint::{canonical_cot_regex, CompiledGrammar};
use crate::generate::{self, FinishReason, SamplingParams, Usage};
use crate::model::kv_cache::KvCache;
use crate::model::text::Positions3;
use crate::model::thinker::Prefill;
use crate::model::thinker::Thinker;
use crate::prompt::conversation::Message;
use crate::prompt::tokenizer::Tokenizer;
use crate::weights::{Checkpoint, LoadOptions};

/// A loaded model ready to serve requests.
pub struct Pipeline {
    pub name: String,
    pub dir: Option<PathBuf>,
    pub thinker: Thinker,
    /// Tokenizer, template, processors and limits: the host work of a request, shared with the
    /// server's validation stage.
    pub preprocessor: Arc<Preprocessor>,
    pub eos_token_ids: Vec<u32>,
    pub device: Device,
    pub dtype: DType,
    /// The coordinate frame the model writes its trajectories in.
    pub plan_frame: crate::plan::Frame,
    /// The kinematic check of every parsed plan: its limits and what an infeasible plan gets.
    pub plan_checks: crate::plan::kinematics::PlanCheckConfig,
    /// KV of prompt prefixes shared by requests (system prompt, a repeated camera frame).
    pub prefix_cache: prefix_cache::PrefixCache,
    /// The towers' outputs for recent media (a camera frame sent again skips the vision encoder).
    pub encoder_cache: prefix_cache::EncoderCache,
    /// Whether a request that leaves `constrain_cot` out decodes within the canonical-CoT grammar:
    /// on for the models that ship with echovla (the demo, whose free output is noise, and
    /// EchoVLA-mini, trained on that format: constrained, all 300 of its test plans parse, 298 free),
    /// off for other checkpoints, whose own format the grammar may not admit.
    pub constrain_cot_by_default: bool,
    grammar: std::sync::OnceLock<Result<CompiledGrammar, String>>,
}

/// Options of one generation.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateOptions {
    pub max_new_tokens: usize,
    pub ignore_eos: bool,
    pub sampling: SamplingParams,
}

impl Default for GenerateOptions {
    fn default() -> Self {
        Self {
            max_new_tokens: 256,
            ignore_eos: false,
            sampling: SamplingParams::greedy(),
        }
    }
}

/// The result of one generation.
#[derive(Debug, Clone, Serialize)]
pub struct GenerateOutput {
    pub text: String,
    pub finish_reason: FinishReason,
    pub usage: Usage,
    pub timings: Timings,
    #[serde(skip)]
    pub generated_ids: Vec<u32>,
}

/// What the decode loop chooses the next token from.
enum Next {
    Logits(Vec<f32>),
    Token(u32),
}

/// What `on_text` receives between prefill chunks and for generated tokens that decode to no text:
/// no text, only the chance to stop the work (return `Break`) without waiting for the next delta.
pub const POLL: &str = "";

impl GenerateOutput {
    /// A generation stopped by its caller before the first token (during the prefill).
    pub(crate) fn stopped(prompt_tokens: usize, start: Instant, mut timings: Timings) -> Self {
        timings.total_ms = ms(start);
        Self {
            text: String::new(),
            finish_reason: FinishReason::Cancelled,
            usage: Usage::new(prompt_tokens, 0),
            timings,
            generated_ids: Vec::new(),
        }
    }
}

impl Pipeline {
    /// Loads a checkpoint directory (or a cached HF repo id).
    pub fn load(model: &str, device: &Device, opts: &LoadOptions) -> Result<Self, PipelineError> {
        let ckpt = Checkpoint::open(model, device, opts)?;
        // The tokenizer and processors first: a broken one fails before gigabytes are read, and the
        // memory its parsing frees is reused by the weights (loaded after it, the peak held both).
        let tokenizer = Tokenizer::from_model_dir(&ckpt.dir, Some(&ckpt.config.thinker))?;
        let eos_token_ids = eos_ids(&ckpt.dir, &ckpt.config.thinker, &tokenizer)?;
        let processors = Processors::from_model_dir(&ckpt.dir)?;
        // The source (tensor name, shape) stays attached to the error.
        let thinker = Thinker::with_quant(&ckpt.config.thinker, ckpt.var_builder(), opts.quant)?;
        ckpt.finish_loading()?;
        if let Some(quant) = opts.quant {
            let (quantized, all) = thinker.text.quantized_matrices();
            tracing::info!(
                %quant,
                quantized,
                all,
                "decoder matrices quantized (those whose input width is not a multiple of {} stay f32)",
                quant.block_size()
            );
        }
        let preprocessor = Preprocessor::new(tokenizer, processors, &ckpt.config.thinker);
        Ok(Self {
            name: model_name(model),
            dir: Some(ckpt.dir.clone()),
            constrain_cot_by_default: false,
            thinker,
            preprocessor: Arc::new(preprocessor),
            eos_token_ids,
            device: device.clone(),
            dtype: ckpt.dtype,
            plan_frame: Default::default(),
            plan_checks: Default::default(),
            prefix_cache: Default::default(),
            encoder_cache: Default::default(),
            grammar: Default::default(),
        })
    }

    pub fn tokenizer(&self) -> &Tokenizer {
        &self.preprocessor.tokenizer
    }

    /// What a request may carry (the server hands its own limits over once, after loading).
    pub fn set_limits(&mut self, limits: RequestLimits) {
        Arc::make_mut(&mut self.preprocessor).limits = limits;
    }

    /// Renders a text conversation (system message optional) through the chat template.
    pub fn text_prompt_ids(&self, messages: &[Message]) -> Result<Vec<u32>, PipelineError> {
        self.preprocessor.text_prompt_ids(messages)
    }

    /// Generates from a text-only prompt. `on_text` receives text deltas and may cancel.
    pub fn generate_text(
        &self,
        prompt_ids: &[u32],
        opts: &GenerateOptions,
        mut dump: Option<&mut Dump>,
        mut on_text: impl FnMut(&str) -> ControlFlow<()>,
    ) -> Result<GenerateOutput, PipelineError> {
        let start = Instant::now();
        let timings = Timings::default();
        if prompt_ids.is_empty() {
            return Err(PipelineError::InvalidRequest("the prompt is empty".into()));
        }
        // Text-only prompts take get_rope_index's 1-D branch: positions 0..L, delta 0.
        let positions = Positions3::text(0, prompt_ids.len());
        self.preprocessor
            .check_context(prompt_ids.len(), opts.max_new_tokens)?;
        let embeds = self.thinker.text.embed(prompt_ids)?;
        let prefilled = match self.prefill_prompt(
            prompt_ids.to_vec(),
            &embeds,
            positions,
            0,
            &prefix_cache::prefix_cuts(
                prompt_ids,
                &self.tokenizer().special,
                &media::PreparedMedia::default(),
                &prefix_cache::MediaDigests::default(),
            ),
            (start, timings),
            dump.as_deref_mut(),
            &mut on_text,
        )? {
            ControlFlow::Continue(prefilled) => prefilled,
            ControlFlow::Break(stopped) => return Ok(stopped),
        };
        self.decode(prefilled, opts, false, dump, &mut on_text)
    }

    /// Prefills a prompt (embeddings `[1, L, D]`) into a fresh KV cache and takes the first logits
    /// (all positions' when dumping): the decode's starting point, or `Break` with the stopped
    /// output when the caller cancelled during the prefill. The longest of `cuts` in the prefix
    /// cache is restored instead of prefilled, and every cut is cached afterwards (not when
    /// dumping, which wants every position's logits).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn prefill_prompt(
        &self,
        ids: Vec<u32>,
        embeds: &Tensor,
        positions: Positions3,
        rope_delta: i64,
        cuts: &[prefix_cache::PrefixKey],
        (start, mut timings): (Instant, Timings),
        dump: Option<&mut Dump>,
        on_text: &mut impl FnMut(&str) -> ControlFlow<()>,
    ) -> Result<ControlFlow<GenerateOutput, Prefilled>, PipelineError> {
        let mut cache = self.thinker.text.new_cache();
        let t = Instant::now();
        let cuts = if dump.is_some() { &[][..] } else { cuts };
        let cached = self.restore_prefix(&mut cache, cuts)?;
        timings.prefix_cached_tokens = cached;
        let l = ids.len();
        let hidden = match self.thinker.prefill_interruptible(
            &embeds.narrow(1, cached, l - cached)?,
            &positions.slice(cached, l),
            &mut cache,
            &mut || on_text(POLL),
        )? {
            Prefill::Done(hidden) => hidden,
            Prefill::Stopped => {
                return Ok(ControlFlow::Break(GenerateOutput::stopped(
                    ids.len(),
                    start,
                    timings,
                )))
            }
        };
        let first_logits = if let Some(dump) = dump {
            let logits = self.thinker.text.logits(&hidden)?.squeeze(0)?;
            record_prompt(dump, &ids, &positions, rope_delta, &logits)?;
            let l = logits.dim(0)?;
            logits.narrow(0, l - 1, 1)?.flatten_all()?.to_vec1()?
        } else {
            self.thinker.last_logits(&hidden)?
        };
        self.prefix_cache.insert(&cache, cuts);
        timings.prefill_ms = ms(t);
        Ok(ControlFlow::Continue(Prefilled {
            ids,
            first_logits,
            cache,
            rope_delta,
            start,
            timings,
        }))
    }

    /// Restores the longest cached prefix among `cuts` into the (empty) `cache`; its length.
    pub(crate) fn restore_prefix(
        &self,
        cache: &mut KvCache,
        cuts: &[prefix_cache::PrefixKey],
    ) -> Result<usize, PipelineError> {
        match self.prefix_cache.lookup(cuts) {
            Some(snapshot) => {
                cache.restore(&snapshot)?;
                Ok(snapshot.seq_len())
            }
            None => Ok(0),
        }
    }

    /// The decode loop after a prefill, shared by every prompt kind.
    pub(crate) fn decode(
        &self,
        prefilled: Prefilled,
        opts: &GenerateOptions,
        constrain_cot: bool,
        dump: Option<&mut Dump>,
        on_text: &mut dyn FnMut(&str) -> ControlFlow<()>,
    ) -> Result<GenerateOutput, PipelineError> {
        let Prefilled {
            ids: prompt_ids,
            first_logits,
            mut cache,
            rope_delta,
            start,
            timings,
        } = prefilled;
        let mut state = DecodeState::new(self, &prompt_ids, opts, constrain_cot)?;
        let mut decoder = self.thinker.decoder(&mut cache, rope_delta);
        // On a GPU, plain greedy decoding takes the argmax there: one id crosses per step.
        let on_device = !self.device.is_cpu() && state.is_plain_greedy();
        let mut next = Next::Logits(first_logits);
        let mut finish = state.is_exhausted().then_some(FinishReason::Length);
        while finish.is_none() {
            let step = match &mut next {
                Next::Logits(logits) => state.advance(self, logits)?,
                Next::Token(token) => state.advance_chosen(self, *token)?,
            };
            // Every token gives the caller a chance to stop, text or not (ignored EOS ids, bytes of
            // an unfinished UTF-8 character).
            let text = if step.delta.is_empty() {
                POLL
            } else {
                &step.delta
            };
            if on_text(text).is_break() {
                finish = Some(FinishReason::Cancelled);
            } else if step.finish.is_some() {
                finish = step.finish;
            } else if on_device {
                next = Next::Token(generate::Decoder::step_greedy(&mut decoder, step.token)?);
            } else {
                next = Next::Logits(generate::Decoder::step(&mut decoder, step.token)?);
            }
        }
        if let Some(dump) = dump {
            let ids: Vec<i64> = state.generated_ids().iter().map(|&i| i as i64).collect();
            dump.put_i64("generated_ids", &ids, &[ids.len()])?;
        }
        let finish = finish.unwrap_or(FinishReason::Length);
        let (output, tail) = state.finish(self, prompt_ids.len(), finish, start, timings)?;
        if !tail.is_empty() {
            let _ = on_text(&tail);
        }
        Ok(output)
    }

    /// The canonical-CoT grammar over this tokenizer, compiled on first use.
    pub fn cot_grammar(&self) -> Result<&CompiledGrammar, PipelineError> {
        let compiled = self.grammar.get_or_init(|| {
            let eos = self
                .eos_token_ids
                .first()
                .copied()
                .unwrap_or(self.tokenizer().special.im_end);
            CompiledGrammar::new(&canonical_cot_regex(6), self.tokenizer(), eos)
                .map_err(|e| e.to_string())
        });
        // A grammar that does not compile over this tokenizer is the server's fault, not the request's.
        compiled.as_ref().map_err(|e| {
            PipelineError::ServerFault(format!("constrained decoding unavailable: {e}"))
        })
    }
}

/// A prompt after its prefill, ready to decode.
pub(crate) struct Prefilled {
    pub ids: Vec<u32>,
    pub first_logits: Vec<f32>,
    pub cache: crate::model::kv_cache::KvCache,
    pub rope_delta: i64,
    /// When the request started (for time to first token).
    pub start: Instant,
    pub timings: Timings,
}

/// Records the prompt side of the dump contract.
pub(crate) fn record_prompt(
    dump: &mut Dump,
    ids: &[u32],
    positions: &Positions3,
    rope_delta: i64,
    logits: &Tensor,
) -> Result<(), PipelineError> {
    let l = ids.len();
    let ids: Vec<i64> = ids.iter().map(|&i| i as i64).collect();
    dump.put_i64("input_ids", &ids, &[l])?;
    let pos: Vec<i64> = [&positions.t, &positions.h, &positions.w]
        .iter()
        .flat_map(|a| a.iter().copied())
        .collect();
    dump.put_i64("position_ids", &pos, &[3, l])?;
    dump.put_i64("rope_deltas", &[rope_delta], &[1])?;
    dump.put_f32("logits", logits)?;
    Ok(())
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn model_name(model: &str) -> String {
    Path::new(model)
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .filter(|n| !n.is_empty())
        .unwrap_or_else(|| model.to_string())
}

/// Stop ids: `generation_config.json`'s `eos_token_id`, else the thinker config's, else `<|im_end|>`.
fn eos_ids(
    dir: &Path,
    cfg: &crate::config::ThinkerConfig,
    tok: &Tokenizer,
) -> Result<Vec<u32>, PipelineError> {
    let path = dir.join("generation_config.json");
    if path.is_file() {
        let text = std::fs::read_to_string(&path).map_err(|e| PipelineError::File {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let json: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| PipelineError::File {
                path: path.clone(),
                message: format!("invalid JSON: {e}"),
            })?;
        if let Some(v) = json.get("eos_token_id") {
            if let Ok(ids) = serde_json::from_value::<crate::config::EosTokenIds>(v.clone()) {
                return Ok(ids.to_vec());
            }
        }
    }
    if let Some(ids) = &cfg.eos_token_id {
        return Ok(ids.to_vec());
    }
    Ok(vec![tok.special.im_end])
}
