//! Placeholder expansion (`Qwen2_5OmniProcessor.__call__`): each `<|AUDIO|>` / `<|IMAGE|>` /
//! `<|VIDEO|>` token of the rendered prompt becomes as many copies as its encoder yields; with
//! audio-in-video the whole `<|VIDEO|>` becomes `<|audio_bos|>` + video and audio tokens interleaved in
//! chunks of `position_id_per_seconds · seconds_per_chunk` time units + `<|audio_eos|>`
//! (`replace_video_with_audio_token`). Done on ids, which is equivalent to the reference's text
//! replacement because placeholders are added tokens that split the text around them.

use super::tokenizer::SpecialTokens;

/// What each placeholder stands for, in order of appearance per kind.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PlaceholderCounts {
    pub audio_tokens: Vec<usize>,
    pub image_tokens: Vec<usize>,
    pub videos: Vec<VideoTokens>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct VideoTokens {
    /// Temporal steps (grid t) and merged tokens per step (h·w / merge²).
    pub steps: usize,
    pub tokens_per_step: usize,
    /// Seconds per temporal step (`video_second_per_grid`).
    pub second_per_grid: f64,
    /// Tokens of the video's own audio track, when it is interleaved (audio-in-video).
    pub audio_track_tokens: Option<usize>,
}

impl VideoTokens {
    pub fn video_tokens(&self) -> usize {
        self.steps * self.tokens_per_step
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PlaceholderError {
    #[error("the prompt has {found} {kind} placeholders but {given} {kind} inputs")]
    CountMismatch {
        kind: &'static str,
        found: usize,
        given: usize,
    },
}

/// Expands placeholders in `ids`.
pub fn expand(
    ids: &[u32],
    special: &SpecialTokens,
    counts: &PlaceholderCounts,
    position_id_per_seconds: u32,
    seconds_per_chunk: u32,
) -> Result<Vec<u32>, PlaceholderError> {
    check_count(ids, special.audio_pad, "audio", counts.audio_tokens.len())?;
    check_count(ids, special.image_pad, "image", counts.image_tokens.len())?;
    check_count(ids, special.video_pad, "video", counts.videos.len())?;
    let (mut a, mut i, mut v) = (0, 0, 0);
    let mut out = Vec::with_capacity(ids.len());
    for &id in ids {
        if id == special.audio_pad {
            out.extend(std::iter::repeat_n(id, counts.audio_tokens[a]));
            a += 1;
        } else if id == special.image_pad {
            out.extend(std::iter::repeat_n(id, counts.image_tokens[i]));
            i += 1;
        } else if id == special.video_pad {
            let video = &counts.videos[v];
            v += 1;
            match video.audio_track_tokens {
                None => out.extend(std::iter::repeat_n(id, video.video_tokens())),
                Some(audio_len) => {
                    let per_chunk = (position_id_per_seconds * seconds_per_chunk) as f64;
                    out.push(special.audio_bos);
                    interleave(
                        video,
                        audio_len,
                        position_id_per_seconds as f64,
                        per_chunk,
                        special,
                        &mut out,
                    );
                    out.push(special.audio_eos);
                }
            }
        } else {
            out.push(id);
        }
    }
    Ok(out)
}

fn check_count(
    ids: &[u32],
    token: u32,
    kind: &'static str,
    given: usize,
) -> Result<(), PlaceholderError> {
    let found = ids.iter().filter(|&&t| t == token).count();
    if found == given {
        Ok(())
    } else {
        Err(PlaceholderError::CountMismatch { kind, found, given })
    }
}

/// Video chunk j then audio chunk j; times in f64 as the processor's numpy code computes them.
fn interleave(
    video: &VideoTokens,
    audio_len: usize,
    per_second: f64,
    per_chunk: f64,
    special: &SpecialTokens,
    out: &mut Vec<u32>,
) {
    let video_times: Vec<f64> = (0..video.steps)
        .flat_map(|k| {
            std::iter::repeat_n(
                k as f64 * video.second_per_grid * per_second,
                video.tokens_per_step,
            )
        })
        .collect();
    let audio_times: Vec<f64> = (0..audio_len).map(|i| i as f64).collect();
    let video_chunks = chunk_lengths(&video_times, per_chunk);
    let audio_chunks = chunk_lengths(&audio_times, per_chunk);
    for j in 0..video_chunks.len().max(audio_chunks.len()) {
        if let Some(&n) = video_chunks.get(j) {
            out.extend(std::iter::repeat_n(special.video_pad, n));
        }
        if let Some(&n) = audio_chunks.get(j) {
            out.extend(std::iter::repeat_n(special.audio_pad, n));
        }
    }
}

/// Lengths of the runs of `times` falling in [c·per_chunk, (c+1)·per_chunk) (`get_chunked_index`,
/// which closes a run at each threshold crossed, so a jump over several thresholds ends one run).
fn chunk_lengths(times: &[f64], per_chunk: f64) -> Vec<usize> {
    let mut out = Vec::new();
    let (mut start, mut chunk) = (0usize, 1.0f64);
    for (i, &t) in times.iter().enumerate() {
        if t >= chunk * per_chunk {
            out.push(i - start);
            start = i;
            chunk += 1.0;
        }
    }
    out.push(times.len() - start);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn special() -> SpecialTokens {
        SpecialTokens {
            im_start: 1,
            im_end: 2,
            end_of_text: 0,
            audio_bos: 3,
            audio_eos: 4,
            audio_pad: 5,
            vision_bos: 6,
            vision_eos: 7,
            image_pad: 8,
            video_pad: 9,
        }
    }

    #[test]
    fn expands_in_order() {
        let counts = PlaceholderCounts {
            audio_tokens: vec![2],
            image_tokens: vec![3, 1],
            videos: vec![],
        };
        let ids = [6, 8, 7, 3, 5, 4, 6, 8, 7];
        let out = expand(&ids, &special(), &counts, 25, 2).unwrap();
        assert_eq!(out, vec![6, 8, 8, 8, 7, 3, 5, 5, 4, 6, 8, 7]);
    }

    #[test]
    fn count_mismatch_is_an_error() {
        let err = expand(&[8, 8], &special(), &PlaceholderCounts::default(), 25, 2).unwrap_err();
        assert_eq!(
            err,
            PlaceholderError::CountMismatch {
                kind: "image",
                found: 2,
                given: 0
            }
        );
    }

    #[test]
    fn audio_in_video_interleaves() {
        // 4 steps × 2 tokens at 1 s per step (t = 0, 25, 50, 75), 60 audio tokens:
        // V4 A50 V4 A10, wrapped in audio bos/eos.
        let counts = PlaceholderCounts {
            videos: vec![VideoTokens {
                steps: 4,
                tokens_per_step: 2,
                second_per_grid: 1.0,
                audio_track_tokens: Some(60),
            }],
            ..Default::default()
        };
        let out = expand(&[6, 9, 7], &special(), &counts, 25, 2).unwrap();
        let mut want = vec![6, 3];
        want.extend([9; 4]);
        want.extend([5; 50]);
        want.extend([9; 4]);
        want.extend([5; 10]);
        want.extend([4, 7]);
        assert_eq!(out, want);
    }
}
