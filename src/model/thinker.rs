//! The thinker: the towers together. Multimodal embeddings are scattered into the token embeddings at
//! their placeholders (as `Qwen2_5OmniThinkerModel.forward`'s masked_scatter), the decoder runs on the
//! 3-D positions of `get_rope_index`, and decoding continues at `cache length + rope_delta`.

use std::ops::ControlFlow;
use std::sync::Arc;

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::audio_encoder::AudioEncoder;
use super::kv_cache::KvCache;
use super::quant::Quant;
use super::rope::RopeTokens;
use super::text::{Positions3, TextModel};
use super::vision_encoder::VisionEncoder;
use crate::config::ThinkerConfig;

#[derive(Debug, thiserror::Error)]
pub enum ThinkerError {
    #[error("text decoder: {0}")]
    Text(#[source] candle_core::Error),
    #[error(transparent)]
    Audio(#[from] super::audio_encoder::AudioEncoderError),
    #[error(transparent)]
    Vision(#[from] super::vision_encoder::VisionEncoderError),
}

/// Prompt tokens per decoder forward during a prefill: bounds the activations' memory (the attention
/// scores are bounded separately, see `attention`) and how long a cancelled request keeps the model.
pub const PREFILL_CHUNK_TOKENS: usize = 512;

/// How a prefill ended.
#[derive(Debug)]
pub enum Prefill {
    /// Final hidden states of every prompt token, `[1, L, H]`.
    Done(Tensor),
    /// Broken off between chunks by the caller.
    Stopped,
}

pub struct Thinker {
    pub text: TextModel,
    /// Shared with streaming sessions (`StreamingAudioEncoder` holds it).
    pub audio: Arc<AudioEncoder>,
    pub vision: VisionEncoder,
    config: ThinkerConfig,
}

impl Thinker {
    /// `vb` rooted at the thinker (see `weights::Checkpoint::var_builder`): `model.*` + `lm_head`,
    /// `audio_tower.*`, `visual.*`.
    pub fn new(config: &ThinkerConfig, vb: VarBuilder) -> std::result::Result<Self, ThinkerError> {
        Self::with_quant(config, vb, None)
    }

    /// With the decoder's matrices in `quant` blocks (`model::quant`).
    pub fn with_quant(
        config: &ThinkerConfig,
        vb: VarBuilder,
        quant: Option<Quant>,
    ) -> std::result::Result<Self, ThinkerError> {
        Ok(Self {
            text: TextModel::with_quant(&config.text_config, vb.clone(), quant)
                .map_err(ThinkerError::Text)?,
            audio: Arc::new(AudioEncoder::new(
                &config.audio_config,
                vb.pp("audio_tower"),
            )?),
            vision: VisionEncoder::new(&config.vision_config, vb.pp("visual"))?,
            config: config.clone(),
        })
    }

    pub fn config(&self) -> &ThinkerConfig {
        &self.config
    }

    /// Prefill: the prompt's embeddings `[1, L, H]` at its positions, in chunks of
    /// [`PREFILL_CHUNK_TOKENS`]. Returns the final hidden states `[1, L, H]`.
    pub fn prefill(
        &self,
        embeds: &Tensor,
        positions: &Positions3,
        cache: &mut KvCache,
    ) -> Result<Tensor> {
        match self
            .prefill_interruptible(embeds, positions, cache, &mut || ControlFlow::Continue(()))?
        {
            Prefill::Done(hidden) => Ok(hidden),
            Prefill::Stopped => candle_core::bail!("an uninterrupted prefill stopped"),
        }
    }

    /// [`Thinker::prefill`] asking `between`, after each chunk but the last, whether to go on.
    /// [`Prefill::Stopped`] when it broke off (the cache then holds the chunks done so far).
    pub fn prefill_interruptible(
        &self,
        embeds: &Tensor,
        positions: &Positions3,
        cache: &mut KvCache,
        between: &mut dyn FnMut() -> ControlFlow<()>,
    ) -> Result<Prefill> {
        let (_, l, _) = embeds.dims3()?;
        if positions.len() != l {
            candle_core::bail!("{} position ids for {l} tokens", positions.len())
        }
        if l <= PREFILL_CHUNK_TOKENS {
            return Ok(Prefill::Done(self.text.forward(embeds, positions, cache)?));
        }
        let mut hidden = Vec::with_capacity(l.div_ceil(PREFILL_CHUNK_TOKENS));
        for start in (0..l).step_by(PREFILL_CHUNK_TOKENS) {
            if start > 0 && between().is_break() {
                return Ok(Prefill::Stopped);
            }
            let end = (start + PREFILL_CHUNK_TOKENS).min(l);
            let chunk = embeds.narrow(1, start, end - start)?;
            hidden.push(
                self.text
                    .forward(&chunk, &positions.slice(start, end), cache)?,
            );
        }
        Ok(Prefill::Done(Tensor::cat(&hidden, 1)?))
    }

    /// Logits (f32, `[vocab]`) of the last row of `hidden` `[1, L, H]`.
    pub fn last_logits(&self, hidden: &Tensor) -> Result<Vec<f32>> {
        let (_, l, _) = hidden.dims3()?;
        self.text
            .logits(&hidden.narrow(1, l - 1, 1)?)?
            .flatten_all()?
            .to_vec1()
    }

    /// A decoder that continues after a prefill of the prompt.
    pub fn decoder<'a>(&'a self, cache: &'a mut KvCache, rope_delta: i64) -> ThinkerDecoder<'a> {
        ThinkerDecoder {
            thinker: self,
            cache,
            rope_delta,
        }
    }
}

/// Feeds one token at a time; the position of a new token is (tokens cached) + rope_delta on all
/// three axes (`compute_3d_position_ids` during decoding).
pub struct ThinkerDecoder<'a> {
    thinker: &'a Thinker,
    cache: &'a mut KvCache,
    rope_delta: i64,
}

impl crate::generate::Decoder for ThinkerDecoder<'_> {
    type Error = candle_core::Error;

    fn step(&mut self, token: u32) -> Result<Vec<f32>> {
        let embeds = self.thinker.text.embed(&[token])?;
        let pos = Positions3::text(self.cache.seq_len() as i64 + self.rope_delta, 1);
        let hidden = self.thinker.text.forward(&embeds, &pos, self.cache)?;
        self.thinker.last_logits(&hidden)
    }

    /// On the CPU as the default (host argmax over the copied row); elsewhere the argmax is taken
    /// on the device and only the id is copied.
    fn step_greedy(&mut self, token: u32) -> Result<u32> {
        if self.thinker.text.device().is_cpu() {
            let logits = self.step(token)?;
            return Ok(crate::generate::sampling::argmax(&logits));
        }
        self.step_argmax_on_device(token)
    }
}

impl ThinkerDecoder<'_> {
    /// Feeds `token`; the next token's argmax taken where the logits are, one id copied back.
    pub(crate) fn step_argmax_on_device(&mut self, token: u32) -> Result<u32> {
        let embeds = self.thinker.text.embed(&[token])?;
        let pos = Positions3::text(self.cache.seq_len() as i64 + self.rope_delta, 1);
        let hidden = self.thinker.text.forward(&embeds, &pos, self.cache)?;
        let (_, l, _) = hidden.dims3()?;
        self.thinker
            .text
            .logits(&hidden.narrow(1, l - 1, 1)?)?
            .flatten_all()?
            .argmax(0)?
            .to_scalar::<u32>()
    }
}

/// The ids and settings of `get_rope_index` in `config`; `vision_start_token_id` where the config
/// names none (the tokenizer's `<|vision_bos|>`).
pub fn rope_tokens(config: &ThinkerConfig, vision_start_token_id: u32) -> RopeTokens {
    RopeTokens {
        image_token_id: config.image_token_index,
        video_token_id: config.video_token_index,
        audio_token_id: config.audio_token_index,
        vision_start_token_id: config
            .vision_start_token_id
            .unwrap_or(vision_start_token_id),
        audio_start_token_id: config.audio_start_token_id,
        spatial_merge_size: config.vision_config.spatial_merge_size,
        position_id_per_seconds: config.position_id_per_seconds as i64,
        seconds_per_chunk: config.seconds_per_chunk as i64,
    }
}
