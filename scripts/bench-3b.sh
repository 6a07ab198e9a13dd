#!/usr/bin/env bash
# The 3B-shaped decoder (Qwen2.5-Omni-3B's text config, random weights drawn at load) in f32, q8_0
# and q4k on this machine, one process each (peak RSS per format): benches/decode_3b.rs.
#   scripts/bench-3b.sh [decode_steps]     (f32 needs ~14 GB of memory)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo bench --bench decode_3b --no-run --quiet
for format in f32 q8_0 q4k; do
  cargo bench --bench decode_3b --quiet -- "$format" "${1:-16}"
done
