//! The mid-size random-weight model shared by the server benches (`ws_latency`, `hostile_clients`,
//! `prompt_memory`): a 12-layer 1024-wide decoder with Qwen2's real 151k vocabulary and the audio and
//! vision towers of the audio/vision benches (460 M thinker parameters).
#![allow(dead_code)]

use std::path::PathBuf;

use candle_core::Device;
use echovla::audio::mel::{FeatureExtractorConfig, LogMelSpectrogram};
use echovla::config::ModelConfig;
use echovla::engine::PipelineBackend;
use echovla::pipeline::{Pipeline, Processors};
use echovla::prompt::tokenizer::Tokenizer;
use echovla::vision::{ImageProcessor, VideoProcessor};
use serde_json::{json, Value};

/// The mid-size thinker: a 12-layer 1024-wide decoder with Qwen2's real 151k vocabulary, the audio
/// and vision towers of the audio/vision benches.
pub fn mid_config() -> Value {
    json!({
        "model_type": "qwen2_5_omni_thinker",
        "audio_token_index": 151646, "image_token_index": 151655, "video_token_index": 151656,
        "audio_start_token_id": 151647, "audio_end_token_id": 151648,
        "vision_start_token_id": 151652, "vision_end_token_id": 151653,
        "bos_token_id": 151644, "eos_token_id": 151645, "pad_token_id": 151643,
        "text_config": {
            "vocab_size": 151936, "hidden_size": 1024, "intermediate_size": 2816,
            "num_hidden_layers": 12, "num_attention_heads": 16, "num_key_value_heads": 4,
            "rope_parameters": {"rope_type": "default", "rope_theta": 1_000_000.0, "mrope_section": [8, 12, 12]}
        },
        "vision_config": {
            "depth": 8, "hidden_size": 640, "num_heads": 10, "intermediate_size": 1728,
            "fullatt_block_indexes": [3, 7], "out_hidden_size": 1024
        },
        "audio_config": {
            "d_model": 512, "encoder_layers": 8, "encoder_attention_heads": 8, "encoder_ffn_dim": 2048,
            "output_dim": 1024
        }
    })
}

/// The median of some timings.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn load_mid() -> Result<PipelineBackend, String> {
    PipelineBackend::new(mid_pipeline()?).map_err(|e| e.to_string())
}

/// The mid-size pipeline itself (deterministic random weights, seed 7).
pub fn mid_pipeline() -> Result<Pipeline, String> {
    let config = ModelConfig::from_json_str(&mid_config().to_string(), "mid-size bench config")
        .map_err(|e| e.to_string())?;
    let dir = root().join("tests/fixtures/tokenizers/qwen2-real");
    let tokenizer =
        Tokenizer::from_model_dir(&dir, Some(&config.thinker)).map_err(|e| e.to_string())?;
    let processors = Processors {
        mel: LogMelSpectrogram::new(FeatureExtractorConfig::omni()),
        image: ImageProcessor::from_config(&json!({}), "bench").map_err(|e| e.to_string())?,
        video: VideoProcessor::from_config(&json!({}), "bench").map_err(|e| e.to_string())?,
    };
    Pipeline::with_random_weights(
        "mid-random",
        &config,
        tokenizer,
        processors,
        7,
        &Device::Cpu,
    )
    .map_err(|e| e.to_string())
}

/// A server on the mid-size model, on a loopback port, ready (its `/ready` answered 200).
pub struct MidServer {
    pub base: String,
    stop: tokio::sync::oneshot::Sender<()>,
    serving: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl MidServer {
    pub async fn start(config: echovla::server::ServerConfig) -> MidServer {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind a loopback port");
        let base = format!("http://{}", listener.local_addr().expect("address"));
        let server = echovla::server::Server::new(config, load_mid);
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let serving = tokio::spawn(server.serve(listener, async move {
            let _ = stopped.await;
        }));
        let t = std::time::Instant::now();
        while reqwest::get(format!("{base}/ready"))
            .await
            .map(|r| r.status() != 200)
            .unwrap_or(true)
        {
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
        eprintln!("mid-size model ready in {:.1} s", t.elapsed().as_secs_f64());
        MidServer {
            base,
            stop,
            serving,
        }
    }

    /// Stops the server and waits until it has drained.
    pub async fn stop(self) {
        let _ = self.stop.send(());
        let _ = self.serving.await;
    }
}
