//! Issue 5: TMRoPE position ids and rope_deltas of transformers' multimodal prompts, from their input
//! ids and media metadata.

mod common;

use common::{fixture, reference};
use echovla::config::ModelConfig;
use echovla::model::rope::{rope_index, RopeInputs, RopeTokens};
use echovla::prompt::conversation::Part;
use echovla::prompt::conversation_file::{self, MediaSource};

fn ints(t: &candle_core::Tensor) -> Vec<i64> {
    t.flatten_all().unwrap().to_vec1::<i64>().unwrap()
}

fn grids(t: Option<&candle_core::Tensor>) -> Vec<[usize; 3]> {
    t.map(|t| {
        ints(t)
            .chunks(3)
            .map(|c| [c[0] as usize, c[1] as usize, c[2] as usize])
            .collect()
    })
    .unwrap_or_default()
}

/// Valid mel frames of a 16 kHz WAV: ceil(samples / 160).
fn mel_frames(path: &std::path::Path) -> usize {
    let r = hound::WavReader::open(path).unwrap();
    (r.duration() as usize).div_ceil(160)
}

#[test]
fn multimodal_positions_match_transformers() {
    let cfg = ModelConfig::from_file(&fixture("models/tiny-omni/config.json"))
        .unwrap()
        .thinker;
    let tok = RopeTokens {
        image_token_id: cfg.image_token_index,
        video_token_id: cfg.video_token_index,
        audio_token_id: cfg.audio_token_index,
        vision_start_token_id: cfg.vision_start_token_id.unwrap(),
        audio_start_token_id: cfg.audio_start_token_id,
        spatial_merge_size: cfg.vision_config.spatial_merge_size,
        position_id_per_seconds: cfg.position_id_per_seconds as i64,
        seconds_per_chunk: cfg.seconds_per_chunk as i64,
    };
    let cases = [
        "mm_audio_image_text",
        "mm_image_audio_text",
        "mm_two_images_text",
        "mm_text_audio",
        "mm_frames_audio",
        "mm_audio_in_video",
    ];
    for case in cases {
        let meta: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(fixture(&format!("cases/{case}/case.json"))).unwrap(),
        )
        .unwrap();
        let r = reference(&format!("cases/{case}/reference.safetensors"));
        let msgs =
            conversation_file::load(&fixture(&format!("cases/{case}/conversation.json"))).unwrap();
        let mut audio_frames = Vec::new();
        for part in msgs.iter().flat_map(|m| &m.parts) {
            match part {
                Part::Audio(MediaSource::Audio(p)) => audio_frames.push(mel_frames(p)),
                Part::Video(MediaSource::Video {
                    audio_track: Some(p),
                    ..
                }) => audio_frames.push(mel_frames(p)),
                _ => {}
            }
        }
        let spg: Vec<f64> = meta["video_second_per_grid"]
            .as_array()
            .map(|a| a.iter().map(|v| v.as_f64().unwrap()).collect())
            .unwrap_or_default();
        let image_grids = grids(r.get("image_grid_thw"));
        let video_grids = grids(r.get("video_grid_thw"));
        let inputs = RopeInputs {
            image_grid_thw: &image_grids,
            video_grid_thw: &video_grids,
            second_per_grids: &spg,
            audio_feature_lengths: &audio_frames,
            use_audio_in_video: meta["flags"]["use_audio_in_video"].as_bool().unwrap(),
        };
        let ids: Vec<u32> = ints(&r["input_ids"]).iter().map(|&i| i as u32).collect();
        let (pos, delta) = rope_index(&ids, &tok, &inputs).unwrap();
        let want = ints(&r["position_ids"]);
        let l = ids.len();
        assert_eq!(pos.t, want[..l], "{case}: t");
        assert_eq!(pos.h, want[l..2 * l], "{case}: h");
        assert_eq!(pos.w, want[2 * l..], "{case}: w");
        assert_eq!(delta, ints(&r["rope_deltas"])[0], "{case}: rope_deltas");
    }
}
