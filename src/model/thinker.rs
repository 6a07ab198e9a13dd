//! The thinker: the towers together. Multimodal embeddings are scattered into the token embeddings at
//! their placeholders (as `Qwen2_5OmniThinkerModel.forward`'s masked_scatter), the decoder runs on the
//! 3-D positions of `get_rope_index`, and decoding continues at `cache length + rope_delta`.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::kv_cache::KvCache;
use super::text::{Positions3, TextModel};
use crate::config::ThinkerConfig;

pub struct Thinker {
    pub text: TextModel,
    config: ThinkerConfig,
}

impl Thinker {
    /// `vb` rooted at the thinker (see `weights::Checkpoint::var_builder`).
    pub fn new(config: &ThinkerConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            text: TextModel::new(&config.text_config, vb)?,
            config: config.clone(),
        })
    }

    pub fn config(&self) -> &ThinkerConfig {
        &self.config
    }

    /// Prefill: the prompt's embeddings at its positions. Returns the final hidden states `[1, L, H]`.
    pub fn prefill(&self, embeds: &Tensor, positions: &Positions3, cache: &mut KvCache) -> Result<Tensor> {
        self.text.forward(embeds, positions, cache)
    }

    /// Logits (f32, `[vocab]`) of the last row of `hidden` `[1, L, H]`.
    pub fn last_logits(&self, hidden: &Tensor) -> Result<Vec<f32>> {
        let (_, l, _) = hidden.dims3()?;
        self.text.logits(&hidden.narrow(1, l - 1, 1)?)?.flatten_all()?.to_vec1()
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
}
