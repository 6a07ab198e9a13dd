//! TMRoPE: the 3-D (time, height, width) position ids of a multimodal prompt, ported from
//! transformers' `Qwen2_5OmniPreTrainedModelForConditionalGeneration.get_rope_index`, including its
//! time-aligned interleaving of a video's frames with its own audio track.
//!
//! The port walks the token ids exactly as the reference does — including its quirks, which change
//! positions and so must be kept: each new run starts at (max of the *previous segment*) + 1, not the
//! global max, and video times are computed in f32 and truncated.

use super::text::Positions3;

/// Token ids and settings `get_rope_index` reads from the config.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RopeTokens {
    pub image_token_id: u32,
    pub video_token_id: u32,
    pub audio_token_id: u32,
    pub vision_start_token_id: u32,
    pub audio_start_token_id: u32,
    pub spatial_merge_size: usize,
    pub position_id_per_seconds: i64,
    pub seconds_per_chunk: i64,
}

/// The multimodal inputs of one prompt, each list in order of appearance.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RopeInputs<'a> {
    /// (t, h, w) patch grids of the images.
    pub image_grid_thw: &'a [[usize; 3]],
    pub video_grid_thw: &'a [[usize; 3]],
    /// Seconds per temporal grid step of each video (temporal_patch_size / fps).
    pub second_per_grids: &'a [f64],
    /// Valid mel frames of each audio (standalone audios and video tracks, in order of appearance).
    pub audio_feature_lengths: &'a [usize],
    pub use_audio_in_video: bool,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RopeError {
    #[error("the prompt has more {0} blocks than inputs were given")]
    MissingInput(&'static str),
    #[error("a {0} placeholder without its start token before it")]
    Malformed(&'static str),
}

pub use super::audio_encoder::output_len as audio_output_len;

/// Positions and the decode delta (`rope_deltas`) of `ids`.
pub fn rope_index(
    ids: &[u32],
    tok: &RopeTokens,
    inputs: &RopeInputs,
) -> Result<(Positions3, i64), RopeError> {
    if inputs.image_grid_thw.is_empty() && inputs.video_grid_thw.is_empty() {
        // get_rope_index's 1-D branch (text-only and audio-only prompts).
        return Ok((Positions3::text(0, ids.len()), 0));
    }
    let mut walk = Walk::default();
    let vision_tokens: Vec<u32> = ids
        .iter()
        .enumerate()
        .filter(|(_, &t)| t == tok.vision_start_token_id)
        .filter_map(|(i, _)| ids.get(i + 1).copied())
        .collect();
    let audio_nums = ids
        .iter()
        .filter(|&&t| t == tok.audio_start_token_id)
        .count();
    let image_nums = vision_tokens
        .iter()
        .filter(|&&t| t == tok.image_token_id)
        .count();
    let video_nums = if inputs.use_audio_in_video {
        vision_tokens
            .iter()
            .filter(|&&t| t == tok.audio_start_token_id)
            .count()
    } else {
        vision_tokens
            .iter()
            .filter(|&&t| t == tok.video_token_id)
            .count()
    };
    let multimodal_nums = if inputs.use_audio_in_video {
        image_nums + audio_nums
    } else {
        image_nums + video_nums + audio_nums
    };
    let (mut remain_images, mut remain_videos, mut remain_audios) =
        (image_nums, video_nums, audio_nums);
    let (mut image_idx, mut video_idx, mut audio_idx) = (0usize, 0usize, 0usize);
    let mut st = 0usize;
    let find = |token: u32, remain: usize, from: usize| -> usize {
        if remain > 0 {
            ids.iter()
                .skip(from)
                .position(|&t| t == token)
                .map(|p| p + from)
                .unwrap_or(ids.len() + 1)
        } else {
            ids.len() + 1
        }
    };
    for _ in 0..multimodal_nums {
        let ed_image = find(tok.image_token_id, remain_images, st);
        let ed_video = find(tok.video_token_id, remain_videos, st);
        let ed_audio = find(tok.audio_token_id, remain_audios, st);
        let min_ed = ed_image.min(ed_video).min(ed_audio);
        if min_ed > ids.len() {
            break;
        }
        if min_ed == ed_audio {
            let text_len = min_ed
                .checked_sub(st + 1)
                .ok_or(RopeError::Malformed("audio"))?;
            walk.text(text_len);
            walk.text(1); // bos
            let feat = *inputs
                .audio_feature_lengths
                .get(audio_idx)
                .ok_or(RopeError::MissingInput("audio"))?;
            let audio_len = audio_output_len(feat);
            walk.text(audio_len);
            walk.text(1); // eos
            st += text_len + 2 + audio_len;
            audio_idx += 1;
            remain_audios -= 1;
        } else if min_ed == ed_image {
            let text_len = min_ed
                .checked_sub(st + 1)
                .ok_or(RopeError::Malformed("image"))?;
            walk.text(text_len);
            walk.text(1);
            let grid = *inputs
                .image_grid_thw
                .get(image_idx)
                .ok_or(RopeError::MissingInput("image"))?;
            let t_index: Vec<i64> = (0..grid[0] as i64)
                .map(|t| t * tok.position_id_per_seconds)
                .collect();
            let block = vision_block(walk.next_start(), grid, &t_index, tok.spatial_merge_size);
            let image_len = block.len();
            walk.push(block);
            walk.text(1);
            st += text_len + 2 + image_len;
            image_idx += 1;
            remain_images -= 1;
        } else if !inputs.use_audio_in_video {
            let text_len = min_ed
                .checked_sub(st + 1)
                .ok_or(RopeError::Malformed("video"))?;
            walk.text(text_len);
            walk.text(1);
            let grid = *inputs
                .video_grid_thw
                .get(video_idx)
                .ok_or(RopeError::MissingInput("video"))?;
            let spg = *inputs
                .second_per_grids
                .get(video_idx)
                .ok_or(RopeError::MissingInput("video"))?;
            let t_index = video_t_index(grid[0], spg, tok.position_id_per_seconds);
            let block = vision_block(walk.next_start(), grid, &t_index, tok.spatial_merge_size);
            let video_len = block.len();
            walk.push(block);
            walk.text(1);
            st += text_len + 2 + video_len;
            video_idx += 1;
            remain_videos -= 1;
        } else {
            // <|vision_bos|><|audio_bos|> share a position; chunks of video then audio follow.
            let text_len = min_ed
                .checked_sub(st + 2)
                .ok_or(RopeError::Malformed("video"))?;
            walk.text(text_len);
            let bos = walk.next_start();
            walk.push(Positions3::text(bos, 1));
            walk.push(Positions3::text(bos, 1));
            let start = walk.next_start();
            let feat = *inputs
                .audio_feature_lengths
                .get(audio_idx)
                .ok_or(RopeError::MissingInput("audio track"))?;
            let audio_len = audio_output_len(feat);
            let audio = Positions3::text(start, audio_len);
            let grid = *inputs
                .video_grid_thw
                .get(video_idx)
                .ok_or(RopeError::MissingInput("video"))?;
            let spg = *inputs
                .second_per_grids
                .get(video_idx)
                .ok_or(RopeError::MissingInput("video"))?;
            let t_index = video_t_index(grid[0], spg, tok.position_id_per_seconds);
            let video = vision_block(start, grid, &t_index, tok.spatial_merge_size);
            let per_chunk = tok.position_id_per_seconds * tok.seconds_per_chunk;
            let video_chunks = chunked_index(&video.t, per_chunk, start);
            let audio_chunks = chunked_index(&audio.t, per_chunk, start);
            for j in 0..video_chunks.len().max(audio_chunks.len()) {
                if let Some(&(a, b)) = video_chunks.get(j) {
                    walk.push(video.slice(a, b));
                }
                if let Some(&(a, b)) = audio_chunks.get(j) {
                    walk.push(audio.slice(a, b));
                }
            }
            let video_len = video.len();
            let eos = walk.next_start();
            walk.push(Positions3::text(eos, 1));
            walk.push(Positions3::text(eos, 1));
            st += text_len + 4 + audio_len + video_len;
            audio_idx += 1;
            video_idx += 1;
            remain_videos -= 1;
            remain_audios -= 1;
        }
    }
    if st < ids.len() {
        walk.text(ids.len() - st);
    }
    let positions = walk.finish();
    let max = positions
        .t
        .iter()
        .chain(&positions.h)
        .chain(&positions.w)
        .copied()
        .max()
        .unwrap_or(-1);
    let delta = max + 1 - ids.len() as i64;
    Ok((positions, delta))
}

/// `(arange(t) · second_per_grid · position_id_per_seconds).long()` in f32, truncated as torch does.
fn video_t_index(grid_t: usize, second_per_grid: f64, per_second: i64) -> Vec<i64> {
    let spg = second_per_grid as f32;
    (0..grid_t)
        .map(|t| ((t as f32 * spg) * per_second as f32) as i64)
        .collect()
}

/// `get_llm_pos_ids_for_vision`: (t, h, w) of every merged patch, temporal step major.
fn vision_block(start: i64, grid: [usize; 3], t_index: &[i64], merge: usize) -> Positions3 {
    let (gh, gw) = (grid[1] / merge, grid[2] / merge);
    let n = t_index.len() * gh * gw;
    let mut p = Positions3 {
        t: Vec::with_capacity(n),
        h: Vec::with_capacity(n),
        w: Vec::with_capacity(n),
    };
    for &t in t_index {
        for h in 0..gh {
            for w in 0..gw {
                p.t.push(start + t);
                p.h.push(start + h as i64);
                p.w.push(start + w as i64);
            }
        }
    }
    p
}

/// `get_chunked_index`: split a monotone list of times into runs of `per_chunk` position units.
fn chunked_index(times: &[i64], per_chunk: i64, remove: i64) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let (mut start, mut chunk) = (0usize, 1i64);
    for (i, &t) in times.iter().enumerate() {
        if t - remove >= chunk * per_chunk {
            out.push((start, i));
            start = i;
            chunk += 1;
        }
    }
    out.push((start, times.len()));
    out
}

/// Segments appended in order; a new run starts after the max of the last segment (the reference's
/// `llm_pos_ids_list[-1].max() + 1`).
#[derive(Default)]
struct Walk {
    segments: Vec<Positions3>,
}

impl Walk {
    fn next_start(&self) -> i64 {
        self.segments
            .iter()
            .rev()
            .find(|s| !s.is_empty())
            .map(|s| {
                s.t.iter()
                    .chain(&s.h)
                    .chain(&s.w)
                    .copied()
                    .max()
                    .unwrap_or(-1)
                    + 1
            })
            .unwrap_or(0)
    }

    fn text(&mut self, len: usize) {
        if len > 0 {
            let start = self.next_start();
            self.segments.push(Positions3::text(start, len));
        }
    }

    fn push(&mut self, p: Positions3) {
        self.segments.push(p);
    }

    fn finish(self) -> Positions3 {
        let mut out = Positions3 {
            t: Vec::new(),
            h: Vec::new(),
            w: Vec::new(),
        };
        for s in &self.segments {
            out.extend(s);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TOK: RopeTokens = RopeTokens {
        image_token_id: 10,
        video_token_id: 11,
        audio_token_id: 12,
        vision_start_token_id: 13,
        audio_start_token_id: 14,
        spatial_merge_size: 2,
        position_id_per_seconds: 25,
        seconds_per_chunk: 2,
    };
    const VE: u32 = 15; // vision end
    const AE: u32 = 16; // audio end

    #[test]
    fn output_length_formula() {
        assert_eq!(audio_output_len(130), 32);
        assert_eq!(audio_output_len(200), 50);
        assert_eq!(audio_output_len(1), 0);
        assert_eq!(audio_output_len(4), 1);
        assert_eq!(audio_output_len(3000), 750);
    }

    #[test]
    fn text_only_is_one_dimensional() {
        let (p, d) = rope_index(&[1, 2, 3], &TOK, &RopeInputs::default()).unwrap();
        assert_eq!(p, Positions3::text(0, 3));
        assert_eq!(d, 0);
    }

    #[test]
    fn image_block_then_text() {
        // text, bos, 2x3 merged grid (grid 4x6 patches), eos, text
        let mut ids = vec![1, 13];
        ids.extend(std::iter::repeat_n(10, 6));
        ids.extend([VE, 2, 3]);
        let grids = [[1, 4, 6]];
        let inputs = RopeInputs {
            image_grid_thw: &grids,
            ..Default::default()
        };
        let (p, d) = rope_index(&ids, &TOK, &inputs).unwrap();
        assert_eq!(p.t, vec![0, 1, 2, 2, 2, 2, 2, 2, 5, 6, 7]);
        assert_eq!(p.h, vec![0, 1, 2, 2, 2, 3, 3, 3, 5, 6, 7]);
        assert_eq!(p.w, vec![0, 1, 2, 3, 4, 2, 3, 4, 5, 6, 7]);
        assert_eq!(d, 8 - 11);
    }

    #[test]
    fn video_times_follow_fps_and_truncate() {
        // 3 temporal steps of a 1x1 merged grid at fps 3 → spg 2/3 s → t = 0, 16, 33.
        let mut ids = vec![13];
        ids.extend([11, 11, 11]);
        ids.push(VE);
        let grids = [[3, 2, 2]];
        let spg = [2.0 / 3.0];
        let inputs = RopeInputs {
            video_grid_thw: &grids,
            second_per_grids: &spg,
            ..Default::default()
        };
        let (p, _) = rope_index(&ids, &TOK, &inputs).unwrap();
        assert_eq!(p.t, vec![0, 1, 17, 34, 35]);
        assert_eq!(p.h, vec![0, 1, 1, 1, 35]);
    }

    #[test]
    fn audio_in_video_interleaves_chunks() {
        // 4 temporal steps at spg 1 s (t = 0,25,50,75), 1 token each; audio of 60 tokens (240 frames).
        // chunks of 50 units: V[0,25] A[0..49] V[50,75] A[50..59].
        let audio_len = audio_output_len(240);
        assert_eq!(audio_len, 60);
        let mut ids = vec![7, 13, 14];
        ids.extend(std::iter::repeat_n(11, 2));
        ids.extend(std::iter::repeat_n(12, 50));
        ids.extend(std::iter::repeat_n(11, 2));
        ids.extend(std::iter::repeat_n(12, 10));
        ids.extend([AE, VE, 8]);
        let grids = [[4, 2, 2]];
        let spg = [1.0];
        let feats = [240];
        let inputs = RopeInputs {
            video_grid_thw: &grids,
            second_per_grids: &spg,
            audio_feature_lengths: &feats,
            use_audio_in_video: true,
            ..Default::default()
        };
        let (p, d) = rope_index(&ids, &TOK, &inputs).unwrap();
        assert_eq!(p.len(), ids.len());
        assert_eq!(&p.t[..3], &[0, 1, 1]); // text, both bos share a position
        assert_eq!(&p.t[3..5], &[2, 27]); // video chunk 0
        assert_eq!(p.t[5], 2); // audio chunk 0 starts with the video
        assert_eq!(&p.t[55..57], &[52, 77]); // video chunk 1
        assert_eq!(p.t[57], 52); // audio 50
        assert_eq!(p.t[66], 61); // last audio
                                 // both eos after the *last segment* (audio, max 61), not the global max 77
        assert_eq!(&p.t[67..69], &[62, 62]);
        assert_eq!(p.t[69], 63);
        assert_eq!(d, 78 - ids.len() as i64);
    }
}
