//! Checkpoint loading: model directory resolution, safetensors shards, LoRA merging, inspection.
