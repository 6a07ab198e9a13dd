//! Vision encoder parity: from each fixture case's `pixel_values` (or `pixel_values_videos`), the
//! embeddings must match transformers' within rel L2 1e-4.

mod common;

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use common::{fixture, reference, rel_l2};
use echovla::config::ModelConfig;
use echovla::model::vision_encoder::VisionEncoder;

const TOLERANCE: f64 = 1e-4;

fn encoder(model: &str) -> VisionEncoder {
    let dir = fixture(&format!("models/{model}"));
    let config = ModelConfig::from_file(&dir.join("config.json")).unwrap();
    let index: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("model.safetensors.index.json")).unwrap(),
    )
    .unwrap();
    let mut shards: Vec<PathBuf> = index["weight_map"]
        .as_object()
        .unwrap()
        .values()
        .map(|f| dir.join(f.as_str().unwrap()))
        .collect();
    shards.sort();
    shards.dedup();
    let vb =
        unsafe { VarBuilder::from_mmaped_safetensors(&shards, DType::F32, &Device::Cpu).unwrap() };
    VisionEncoder::new(&config.thinker.vision_config, vb.pp("thinker").pp("visual")).unwrap()
}

fn grids(t: &Tensor) -> Vec<[usize; 3]> {
    t.to_vec2::<i64>()
        .unwrap()
        .iter()
        .map(|g| [g[0] as usize, g[1] as usize, g[2] as usize])
        .collect()
}

/// (pixel values, grids, embeddings) of a case, image or video.
fn case(name: &str) -> (Tensor, Vec<[usize; 3]>, Tensor) {
    let r = reference(&format!("cases/{name}/reference.safetensors"));
    let (pixels, grid, embeds) = if r.contains_key("pixel_values") {
        ("pixel_values", "image_grid_thw", "image_embeds")
    } else {
        ("pixel_values_videos", "video_grid_thw", "video_embeds")
    };
    (r[pixels].clone(), grids(&r[grid]), r[embeds].clone())
}

fn check(encoder: &VisionEncoder, name: &str) {
    let (pixels, grid, expected) = case(name);
    let got = encoder.forward(&pixels, &grid).unwrap();
    assert_eq!(got.dims(), expected.dims(), "{name}");
    let err = rel_l2(&got, &expected).unwrap();
    println!("{name}: grid {grid:?}, rel L2 {err:.3e}");
    assert!(err < TOLERANCE, "{name}: rel L2 {err:.3e}");
}

#[test]
fn images_with_padded_windows_match_transformers() {
    let enc = encoder("tiny-omni");
    // Merged 4×7 (a whole empty window row + a padded column) and 5×6 (padded rows and columns).
    check(&enc, "vision_img_196x112");
    check(&enc, "vision_img_168x140");
    check(&enc, "vision_resize_1600x900");
}

#[test]
fn clips_match_transformers() {
    let enc = encoder("tiny-omni");
    check(&enc, "vision_video_4f");
    // 3 frames padded to 4 by the processor; merged width 4 gives an empty window column.
    check(&enc, "vision_video_3f");
}

#[test]
fn several_inputs_in_one_forward_equal_separate_runs() {
    let enc = encoder("tiny-omni");
    let names = [
        "vision_img_196x112",
        "vision_video_3f",
        "vision_img_168x140",
    ];
    let cases: Vec<_> = names.iter().map(|n| case(n)).collect();
    let pixels = Tensor::cat(&cases.iter().map(|c| c.0.clone()).collect::<Vec<_>>(), 0).unwrap();
    let grid: Vec<[usize; 3]> = cases.iter().flat_map(|c| c.1.clone()).collect();
    let expected = Tensor::cat(&cases.iter().map(|c| c.2.clone()).collect::<Vec<_>>(), 0).unwrap();
    let got = enc.forward(&pixels, &grid).unwrap();
    let err = rel_l2(&got, &expected).unwrap();
    assert!(err < TOLERANCE, "batched rel L2 {err:.3e}");
}

#[test]
fn bad_inputs_are_refused() {
    let enc = encoder("tiny-omni");
    let (pixels, grid, _) = case("vision_img_196x112");
    let err = enc.forward(&pixels, &[[1, 8, 10]]).unwrap_err();
    assert!(err.to_string().contains("rows"), "{err}");
    let err = enc
        .forward(&pixels.narrow(1, 0, 100).unwrap(), &grid)
        .unwrap_err();
    assert!(err.to_string().contains("1176"), "{err}");
    let err = enc.forward(&pixels, &[[1, 7, 16]]).unwrap_err();
    assert!(err.to_string().contains("spatial_merge_size"), "{err}");
}

#[test]
fn missing_weights_name_the_tensor() {
    let dir = fixture("models/tiny-omni");
    let config = ModelConfig::from_file(&dir.join("config.json")).unwrap();
    let empty: std::collections::HashMap<String, Tensor> = Default::default();
    let vb = VarBuilder::from_tensors(empty, DType::F32, &Device::Cpu);
    let err = VisionEncoder::new(&config.thinker.vision_config, vb.pp("thinker").pp("visual"))
        .err()
        .expect("an empty checkpoint has no vision weights");
    assert!(
        err.to_string()
            .contains("thinker.visual.patch_embed.proj.weight"),
        "{err}"
    );
}

/// Records the name and shape of every tensor a model asks for, answering with zeros.
#[derive(Clone, Default)]
struct Recorder(std::sync::Arc<std::sync::Mutex<Vec<NamedShape>>>);

type NamedShape = (String, Vec<usize>);

impl candle_nn::var_builder::SimpleBackend for Recorder {
    fn get(
        &self,
        s: candle_core::Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.0
            .lock()
            .unwrap()
            .push((name.to_string(), s.dims().to_vec()));
        Tensor::zeros(s, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("unexpected unchecked read of {name}")
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

#[test]
fn reads_exactly_the_checkpoints_vision_tensors() {
    let dir = fixture("models/tiny-omni");
    let config = ModelConfig::from_file(&dir.join("config.json")).unwrap();
    let recorder = Recorder::default();
    let vb = VarBuilder::from_backend(Box::new(recorder.clone()), DType::F32, Device::Cpu);
    VisionEncoder::new(&config.thinker.vision_config, vb.pp("thinker").pp("visual")).unwrap();
    let mut asked: Vec<NamedShape> = recorder.0.lock().unwrap().clone();
    asked.sort();

    let mut stored = Vec::new();
    let index: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("model.safetensors.index.json")).unwrap(),
    )
    .unwrap();
    let mut shards: Vec<&str> = index["weight_map"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_str().unwrap())
        .collect();
    shards.sort_unstable();
    shards.dedup();
    for shard in shards {
        let data = std::fs::read(dir.join(shard)).unwrap();
        let st = safetensors::SafeTensors::deserialize(&data).unwrap();
        for (name, view) in st.tensors() {
            if name.starts_with("thinker.visual.") {
                stored.push((name, view.shape().to_vec()));
            }
        }
    }
    stored.sort();
    assert_eq!(asked, stored);
}
