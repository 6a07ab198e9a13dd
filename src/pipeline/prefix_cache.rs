//! Prefix cache: the decoder's KV of a prompt prefix that many requests share — the system prompt,
//! the fixed start of the driving turn, a camera frame sent again — computed once and restored into
//! later requests' caches, so that only the rest of their prompt is prefilled.
//!
//! A prefix is cut only at a message or media boundary (just after an `<|im_end|>`, just before a
//! `<|vision_bos|>` / `<|audio_bos|>`, just after its end token), and keyed by its token ids together with a digest of every media item it
//! contains (the preprocessed pixels / log-mel features and their grids), since placeholder tokens
//! alone do not say what they stand for. Entries are bounded in bytes and evicted least recently
//! used first. Prompts with audio interleaved in video are not cached (their placeholders are not one
//! run per item).
//!
//! Beside it, [`EncoderCache`] keeps the towers' outputs for the last media inputs (a camera frame
//! sent again skips the vision encoder, whatever the text around it), keyed by the same digests.

use std::collections::HashMap;
use std::hash::{DefaultHasher, Hash, Hasher};
use std::sync::{Arc, Mutex};

use serde::Serialize;

use super::media::PreparedMedia;
use crate::model::kv_cache::{KvCache, KvSnapshot};
use crate::prompt::tokenizer::SpecialTokens;

/// What `/metrics` reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct PrefixCacheStats {
    /// Prompts looked up.
    pub lookups: u64,
    /// Prompts that found a cached prefix.
    pub hits: u64,
    /// Prompt tokens restored from the cache rather than prefilled.
    pub hit_tokens: u64,
    pub entries: u64,
    pub bytes: u64,
    pub evictions: u64,
}

/// A cut of a prompt: the prefix's length and its key.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PrefixKey {
    pub len: usize,
    key: u64,
}

struct Entry {
    snapshot: Arc<KvSnapshot>,
    last_used: u64,
}

#[derive(Default)]
struct Inner {
    entries: HashMap<u64, Entry>,
    used_bytes: usize,
    tick: u64,
    stats: PrefixCacheStats,
}

/// Bounded in bytes (0: off). Shared by reference: lookups and inserts lock briefly.
pub struct PrefixCache {
    budget_bytes: usize,
    inner: Mutex<Inner>,
}

impl Default for PrefixCache {
    fn default() -> Self {
        Self::new(DEFAULT_PREFIX_CACHE_BYTES)
    }
}

/// 256 MiB: on the 3B model (≈ 36 KiB of f32 KV per token) ≈ 7 k cached prefix tokens.
pub const DEFAULT_PREFIX_CACHE_BYTES: usize = 256 << 20;

impl PrefixCache {
    pub fn new(budget_bytes: usize) -> Self {
        Self {
            budget_bytes,
            inner: Mutex::new(Inner::default()),
        }
    }

    pub fn is_enabled(&self) -> bool {
        self.budget_bytes > 0
    }

    pub fn stats(&self) -> PrefixCacheStats {
        self.inner.lock().map(|i| i.stats).unwrap_or_default()
    }

    /// The longest cached prefix among `cuts` (a hit is counted), or `None`.
    pub fn lookup(&self, cuts: &[PrefixKey]) -> Option<Arc<KvSnapshot>> {
        if !self.is_enabled() {
            return None;
        }
        let mut inner = self.inner.lock().ok()?;
        inner.stats.lookups += 1;
        inner.tick += 1;
        let tick = inner.tick;
        let found = cuts.iter().rev().find_map(|cut| {
            let entry = inner.entries.get_mut(&cut.key)?;
            (entry.snapshot.seq_len() == cut.len).then(|| {
                entry.last_used = tick;
                entry.snapshot.clone()
            })
        })?;
        inner.stats.hits += 1;
        inner.stats.hit_tokens += found.seq_len() as u64;
        Some(found)
    }

    /// Stores every cut of a prefilled prompt that is not cached yet, then evicts least recently used
    /// entries down to the budget. A failed copy only means no entry.
    pub fn insert(&self, cache: &KvCache, cuts: &[PrefixKey]) {
        if !self.is_enabled() {
            return;
        }
        let Ok(mut inner) = self.inner.lock() else {
            return;
        };
        for cut in cuts {
            // Longer cuts are younger: of one prompt's prefixes the shortest goes first.
            inner.tick += 1;
            let tick = inner.tick;
            if cut.len > cache.seq_len() {
                continue;
            }
            if let Some(entry) = inner.entries.get_mut(&cut.key) {
                entry.last_used = tick;
                continue;
            }
            let Ok(snapshot) = cache.snapshot(cut.len) else {
                continue;
            };
            if snapshot.bytes() > self.budget_bytes {
                continue;
            }
            inner.used_bytes += snapshot.bytes();
            inner.entries.insert(
                cut.key,
                Entry {
                    snapshot: Arc::new(snapshot),
                    last_used: tick,
                },
            );
        }
        while inner.used_bytes > self.budget_bytes {
            let Some((&oldest, _)) = inner.entries.iter().min_by_key(|(_, e)| e.last_used) else {
                break;
            };
            if let Some(e) = inner.entries.remove(&oldest) {
                inner.used_bytes -= e.snapshot.bytes();
                inner.stats.evictions += 1;
            }
        }
        inner.stats.entries = inner.entries.len() as u64;
        inner.stats.bytes = inner.used_bytes as u64;
    }
}

/// The towers' outputs for recent media inputs: one entry per tower call (all images of a prompt go
/// through the vision tower together), keyed by the digests of what went in. Same inputs, same
/// outputs: a hit is exactly what the tower would compute.
pub struct EncoderCache {
    capacity: usize,
    inner: Mutex<Vec<(u64, candle_core::Tensor)>>,
}

/// Tower calls remembered (most recent first): a few camera frames and commands.
pub const ENCODER_CACHE_ENTRIES: usize = 16;

impl Default for EncoderCache {
    fn default() -> Self {
        Self::new(ENCODER_CACHE_ENTRIES)
    }
}

impl EncoderCache {
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity,
            inner: Mutex::new(Vec::new()),
        }
    }

    /// The cached output for `key`, or `compute`'s (then cached).
    pub fn get_or_compute<E>(
        &self,
        key: u64,
        compute: impl FnOnce() -> Result<candle_core::Tensor, E>,
    ) -> Result<candle_core::Tensor, E> {
        if self.capacity == 0 {
            return compute();
        }
        if let Ok(mut entries) = self.inner.lock() {
            if let Some(pos) = entries.iter().position(|(k, _)| *k == key) {
                let entry = entries.remove(pos);
                let tensor = entry.1.clone();
                entries.insert(0, entry);
                return Ok(tensor);
            }
        }
        let tensor = compute()?;
        if let Ok(mut entries) = self.inner.lock() {
            entries.insert(0, (key, tensor.clone()));
            entries.truncate(self.capacity);
        }
        Ok(tensor)
    }
}

/// One key for several digests (one tower call over several items).
pub fn combined(digests: &[u64]) -> u64 {
    let mut h = DefaultHasher::new();
    digests.hash(&mut h);
    h.finish()
}

/// The cuts of a prompt, shortest first: every message and media boundary strictly inside it (at least one token
/// is left to prefill, for the first logits). None when audio is interleaved in video.
pub fn prefix_cuts(
    ids: &[u32],
    special: &SpecialTokens,
    media: &PreparedMedia,
    digests: &MediaDigests,
) -> Vec<PrefixKey> {
    if media.use_audio_in_video {
        return Vec::new();
    }
    let (mut images, mut audios, mut videos) = (
        digests.images.iter(),
        digests.audios.iter(),
        digests.videos.iter(),
    );
    let mut hasher = DefaultHasher::new();
    let mut cuts = Vec::new();
    let mut previous = None;
    for (i, &id) in ids.iter().enumerate() {
        let starts_media = id == special.vision_bos || id == special.audio_bos;
        if starts_media && i > 0 {
            cuts.push(PrefixKey {
                len: i,
                key: hasher.clone().finish(),
            });
        }
        id.hash(&mut hasher);
        // A run of placeholders stands for the next item of its kind: its digest joins the key.
        if previous != Some(id) {
            let digest = if id == special.image_pad {
                images.next()
            } else if id == special.audio_pad {
                audios.next()
            } else if id == special.video_pad {
                videos.next()
            } else {
                None
            };
            if let Some(d) = digest {
                d.hash(&mut hasher);
            }
        }
        previous = Some(id);
        let ends_part = id == special.vision_eos || id == special.audio_eos || id == special.im_end;
        if ends_part && i + 1 < ids.len() {
            cuts.push(PrefixKey {
                len: i + 1,
                key: hasher.clone().finish(),
            });
        }
    }
    cuts.dedup_by_key(|c| c.len);
    cuts
}

/// One digest per media item, in order of appearance per kind.
#[derive(Debug, Clone, Default)]
pub struct MediaDigests {
    pub images: Vec<u64>,
    pub audios: Vec<u64>,
    pub videos: Vec<u64>,
}

impl MediaDigests {
    pub fn of(media: &PreparedMedia) -> Self {
        let mut images = Vec::new();
        if let Some(input) = &media.images {
            let mut row = 0;
            for grid in &input.grid_thw {
                let rows = grid[0] * grid[1] * grid[2];
                let values = input
                    .pixel_values
                    .get(row * input.row_len..(row + rows) * input.row_len)
                    .unwrap_or(&[]);
                images.push(digest(grid, values));
                row += rows;
            }
        }
        let audios = media
            .audios
            .iter()
            .map(|a| digest(&[a.n_mels, a.n_frames, a.padded_frames], &a.data))
            .collect();
        let videos = media
            .videos
            .iter()
            .map(|v| {
                let grid = v.input.grid_thw.first().copied().unwrap_or_default();
                digest(&grid, &v.input.pixel_values) ^ v.second_per_grid.to_bits()
            })
            .collect();
        Self {
            images,
            audios,
            videos,
        }
    }
}

fn digest(shape: &[usize], values: &[f32]) -> u64 {
    let mut h = DefaultHasher::new();
    shape.hash(&mut h);
    h.write(bytemuck::cast_slice(values));
    h.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::audio::mel::Features;
    use crate::vision::preprocess::VisionInput;

    fn special() -> SpecialTokens {
        SpecialTokens {
            im_start: 30,
            im_end: 31,
            end_of_text: 32,
            vision_bos: 10,
            vision_eos: 11,
            image_pad: 12,
            audio_bos: 20,
            audio_eos: 21,
            audio_pad: 22,
            video_pad: 13,
        }
    }

    fn media(image: f32, audio: f32) -> PreparedMedia {
        PreparedMedia {
            images: Some(VisionInput {
                pixel_values: vec![image; 8],
                row_len: 2,
                grid_thw: vec![[1, 2, 2]],
            }),
            audios: vec![Features {
                n_mels: 2,
                n_frames: 2,
                data: vec![audio; 4],
                log_max: 0.0,
                padded_frames: 2,
            }],
            ..PreparedMedia::default()
        }
    }

    // system message, image, audio, text
    const IDS: [u32; 13] = [1, 2, 31, 10, 12, 12, 11, 20, 22, 22, 21, 4, 5];

    #[test]
    fn cuts_at_message_and_media_boundaries_keyed_by_content() {
        let s = special();
        let cuts = |m: &PreparedMedia| prefix_cuts(&IDS, &s, m, &MediaDigests::of(m));
        let a = cuts(&media(0.5, 0.1));
        assert_eq!(a.iter().map(|c| c.len).collect::<Vec<_>>(), vec![3, 7, 11]);
        // Same text, other image: only the cut before the image is shared.
        let b = cuts(&media(0.6, 0.1));
        assert_eq!(a[0], b[0]);
        assert_ne!(a[1], b[1]);
        // Same image, other audio: shared up to the end of the image.
        let c = cuts(&media(0.5, 0.2));
        assert_eq!(&a[..2], &c[..2]);
        assert_ne!(a[2], c[2]);
    }

    #[test]
    fn longest_hit_and_lru_eviction() -> candle_core::Result<()> {
        use candle_core::{Device, Tensor};
        let mut kv = KvCache::new(1, 16);
        kv.reserve(12);
        let t = Tensor::zeros((1, 1, 12, 4), candle_core::DType::F32, &Device::Cpu)?;
        kv.append(0, &t, &t)?;
        kv.commit(12);
        let m = media(0.5, 0.1);
        let cuts = prefix_cuts(&IDS, &special(), &m, &MediaDigests::of(&m));
        // Room for the two longer prefixes only (7 + 11 tokens × 2 tensors × 4 floats × 4 bytes):
        // the shortest, least recently used, is evicted.
        let cache = PrefixCache::new((7 + 11) * 32);
        assert!(cache.lookup(&cuts).is_none());
        cache.insert(&kv, &cuts);
        let stats = cache.stats();
        assert_eq!((stats.entries, stats.evictions), (2, 1));
        let hit = cache.lookup(&cuts).expect("a cached prefix");
        assert_eq!(hit.seq_len(), 11);
        assert_eq!(cache.stats().hit_tokens, 11);
        assert!(cache.lookup(&cuts[..1]).is_none());
        // Off: nothing is kept.
        let off = PrefixCache::new(0);
        off.insert(&kv, &cuts);
        assert!(off.lookup(&cuts).is_none());
        Ok(())
    }

    #[test]
    fn encoder_outputs_are_reused_by_key() -> candle_core::Result<()> {
        use candle_core::{Device, Tensor};
        let cache = EncoderCache::new(2);
        let mut calls = 0;
        let mut get = |key: u64| {
            cache.get_or_compute(key, || {
                calls += 1;
                Tensor::new(&[key as f32], &Device::Cpu)
            })
        };
        assert_eq!(get(1)?.to_vec1::<f32>()?, [1.0]);
        assert_eq!(get(1)?.to_vec1::<f32>()?, [1.0]);
        get(2)?;
        get(3)?; // evicts 1, the least recently used
        get(1)?;
        assert_eq!(calls, 4);
        Ok(())
    }
}
