//! A multimodal prompt through the thinker, once the [`Preprocessor`](super::Preprocessor) has
//! prepared it (media, placeholders, TMRoPE positions): encoders → embeddings scattered at their
//! placeholders (`masked_scatter` in `Qwen2_5OmniThinkerModel.forward`) → prefill → decode.

use std::ops::ControlFlow;
use std::time::Instant;

use candle_core::{Device, Tensor};

use super::media::PreparedMedia;
use super::prefix_cache::{combined, MediaDigests};
use super::request::{Conversation, RequestOptions};
use super::{GenerateOutput, Pipeline, PipelineError, PreparedPrompt, Timings};
use crate::dump::Dump;

/// Encoder outputs of one prompt, each in order of appearance.
pub(crate) struct Embeddings {
    pub audio: Option<Tensor>,
    pub image: Option<Tensor>,
    pub video: Option<Tensor>,
}

/// A prompt ready for the decoder: ids (placeholders expanded), their fused embeddings and TMRoPE
/// positions. What comes before the prefill, for one request or a batched sequence.
pub(crate) struct EmbeddedPrompt {
    pub ids: Vec<u32>,
    /// `[L, hidden]`.
    pub embeds: Tensor,
    pub positions: crate::model::text::Positions3,
    pub rope_delta: i64,
    /// Where the prompt may be cut for the prefix cache.
    pub cuts: Vec<super::prefix_cache::PrefixKey>,
    pub start: Instant,
    pub timings: Timings,
}

impl Pipeline {
    /// Runs a conversation (any mix and order of text, image, audio and video parts), its prompt
    /// prepared on this thread.
    pub fn run(
        &self,
        conversation: &Conversation,
        opts: &RequestOptions,
        dump: Option<&mut Dump>,
        on_text: impl FnMut(&str) -> ControlFlow<()>,
    ) -> Result<GenerateOutput, PipelineError> {
        let prompt = self.preprocessor.prepare_prompt(conversation, opts)?;
        self.generate(&prompt, opts, dump, on_text)
    }

    /// Generates from a prepared prompt: encoders → fused embeddings → prefill → decode.
    pub fn generate(
        &self,
        prompt: &PreparedPrompt,
        opts: &RequestOptions,
        mut dump: Option<&mut Dump>,
        mut on_text: impl FnMut(&str) -> ControlFlow<()>,
    ) -> Result<GenerateOutput, PipelineError> {
        let EmbeddedPrompt {
            ids,
            embeds,
            positions,
            rope_delta,
            cuts,
            start,
            timings,
        } = self.embed_prompt(prompt, dump.as_deref_mut())?;
        let prefilled = match self.prefill_prompt(
            ids,
            &embeds.unsqueeze(0)?,
            positions,
            rope_delta,
            &cuts,
            (start, timings),
            dump.as_deref_mut(),
            &mut on_text,
        )? {
            ControlFlow::Continue(prefilled) => prefilled,
            ControlFlow::Break(stopped) => return Ok(stopped),
        };
        self.decode(
            prefilled,
            &opts.generate,
            opts.constrain_cot.unwrap_or(self.constrain_cot_by_default),
            dump,
            &mut on_text,
        )
    }

    /// A prepared prompt through the encoders, their rows fused at the placeholders.
    pub(crate) fn embed_prompt(
        &self,
        prompt: &PreparedPrompt,
        mut dump: Option<&mut Dump>,
    ) -> Result<EmbeddedPrompt, PipelineError> {
        let mut timings = prompt.timings;
        if let Some(dump) = dump.as_deref_mut() {
            record_media(dump, &prompt.media)?;
        }
        let embeddings = self.encode(&prompt.media, &prompt.digests, &mut timings, dump)?;
        let embeds = self.fuse(&prompt.ids, &embeddings)?;
        Ok(EmbeddedPrompt {
            ids: prompt.ids.clone(),
            embeds,
            positions: prompt.positions.clone(),
            rope_delta: prompt.rope_delta,
            cuts: prompt.cuts.clone(),
            start: prompt.start,
            timings,
        })
    }

    /// The towers over the prompt's media; an input seen recently is taken from the encoder cache.
    pub(crate) fn encode(
        &self,
        media: &PreparedMedia,
        digests: &MediaDigests,
        timings: &mut Timings,
        dump: Option<&mut Dump>,
    ) -> Result<Embeddings, PipelineError> {
        let device = &self.device;
        let t = Instant::now();
        let audio = if media.audios.is_empty() {
            None
        } else {
            Some(
                self.encoder_cache
                    .get_or_compute(combined(&digests.audios), || {
                        let features = media
                            .audios
                            .iter()
                            .map(|f| f.to_tensor(device))
                            .collect::<candle_core::Result<Vec<_>>>()?;
                        let outs = self.thinker.audio.forward_batch(&features)?;
                        Ok::<_, PipelineError>(Tensor::cat(&outs, 0)?)
                    })?,
            )
        };
        timings.audio_encoder_ms = ms(t);
        let t = Instant::now();
        let image = match &media.images {
            Some(images) => Some(self.encoder_cache.get_or_compute(
                combined(&digests.images),
                || {
                    Ok::<_, PipelineError>(self.thinker.vision.forward(
                        &images.to_tensor(device)?.to_dtype(self.dtype)?,
                        &images.grid_thw,
                    )?)
                },
            )?),
            None => None,
        };
        let video = if media.videos.is_empty() {
            None
        } else {
            let outs = media
                .videos
                .iter()
                .map(|v| {
                    let pixels = v.input.to_tensor(device)?.to_dtype(self.dtype)?;
                    Ok(self.thinker.vision.forward(&pixels, &v.input.grid_thw)?)
                })
                .collect::<Result<Vec<_>, PipelineError>>()?;
            Some(Tensor::cat(&outs, 0)?)
        };
        timings.vision_encoder_ms = ms(t);
        if let Some(dump) = dump {
            for (name, t) in [
                ("audio_embeds", &audio),
                ("image_embeds", &image),
                ("video_embeds", &video),
            ] {
                if let Some(t) = t {
                    dump.put_f32(name, t)?;
                }
            }
        }
        Ok(Embeddings {
            audio,
            image,
            video,
        })
    }

    /// Token embeddings with the placeholder rows replaced, in order, by the encoders' rows.
    pub(crate) fn fuse(&self, ids: &[u32], e: &Embeddings) -> Result<Tensor, PipelineError> {
        let text = self.thinker.text.embed(ids)?.squeeze(0)?;
        let special = &self.tokenizer().special;
        let source = |id: u32| -> Option<(usize, &'static str)> {
            if id == special.audio_pad {
                Some((0, "audio"))
            } else if id == special.image_pad {
                Some((1, "image"))
            } else if id == special.video_pad {
                Some((2, "video"))
            } else {
                None
            }
        };
        let tables = [&e.audio, &e.image, &e.video];
        let mut offsets = [0usize; 3];
        let mut pieces = Vec::new();
        let mut i = 0;
        while i < ids.len() {
            let kind = source(ids[i]);
            let mut j = i + 1;
            while j < ids.len() && source(ids[j]).map(|k| k.0) == kind.map(|k| k.0) {
                j += 1;
            }
            match kind {
                None => pieces.push(text.narrow(0, i, j - i)?),
                Some((k, name)) => {
                    let table = tables[k].as_ref().ok_or_else(|| {
                        PipelineError::InvalidRequest(format!(
                            "{name} placeholder tokens without {name} input"
                        ))
                    })?;
                    let rows = table.dim(0)?;
                    if offsets[k] + (j - i) > rows {
                        return Err(PipelineError::InvalidRequest(format!(
                            "{name} features and {name} tokens do not match: {rows} rows for more placeholders"
                        )));
                    }
                    pieces.push(table.narrow(0, offsets[k], j - i)?.to_dtype(text.dtype())?);
                    offsets[k] += j - i;
                }
            }
            i = j;
        }
        for (k, name) in ["audio", "image", "video"].iter().enumerate() {
            if let Some(t) = tables[k] {
                if t.dim(0)? != offsets[k] {
                    return Err(PipelineError::InvalidRequest(format!(
                        "{name} features and {name} tokens do not match: {} rows, {} placeholders",
                        t.dim(0)?,
                        offsets[k]
                    )));
                }
            }
        }
        Ok(Tensor::cat(&pieces, 0)?)
    }
}

/// The preprocessing side of the dump contract.
fn record_media(dump: &mut Dump, media: &PreparedMedia) -> Result<(), PipelineError> {
    let cpu = Device::Cpu;
    if !media.audios.is_empty() {
        let parts = media
            .audios
            .iter()
            .map(|f| f.to_tensor(&cpu))
            .collect::<candle_core::Result<Vec<_>>>()?;
        dump.put_f32("input_features", &Tensor::cat(&parts, 1)?)?;
    }
    if let Some(images) = &media.images {
        dump.put_f32("pixel_values", &images.to_tensor(&cpu)?)?;
        dump.put_i64(
            "image_grid_thw",
            &images.grid_thw_i64(),
            &[images.grid_thw.len(), 3],
        )?;
    }
    if !media.videos.is_empty() {
        let pixels = media
            .videos
            .iter()
            .map(|v| v.input.to_tensor(&cpu))
            .collect::<Result<Vec<_>, _>>()?;
        dump.put_f32("pixel_values_videos", &Tensor::cat(&pixels, 0)?)?;
        let grids: Vec<i64> = media
            .videos
            .iter()
            .flat_map(|v| v.input.grid_thw_i64())
            .collect();
        dump.put_i64("video_grid_thw", &grids, &[media.videos.len(), 3])?;
    }
    Ok(())
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
