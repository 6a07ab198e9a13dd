#!/usr/bin/env bash
# Serving figures of issue 12 on one checkpoint, server and load generator on this machine:
#  1. continuous batching: streamed text plans (32 tokens each) at concurrency 1, 4, 8, 16 —
#     aggregate tokens/s and p99 inter-token latency;
#  2. prefix cache: camera + speech plans at concurrency 1, the same inputs every time, with the
#     cache on (the first request is the only cold one) and off — time to first token.
# Usage: scripts/bench-serving.sh MODEL_DIR [PORT]   (the mid-size checkpoint: cargo bench --bench
# load_memory -- DIR writes one). Results go to stdout as loadgen's summaries.
set -euo pipefail
cd "$(dirname "$0")/.."
model=${1:?usage: scripts/bench-serving.sh MODEL_DIR [PORT]}
port=${2:-18080}
cargo build --release --bin echovla --bin loadgen
bin=target/release
url=http://127.0.0.1:$port

serve() {
  "$bin/echovla" serve --model "$model" --port "$port" --queue-capacity 64 "$@" >/tmp/bench-serving.log 2>&1 &
  server=$!
  for _ in $(seq 600); do
    curl -sf "$url/ready" >/dev/null && return 0
    sleep 0.5
  done
  echo "the server did not become ready" >&2
  cat /tmp/bench-serving.log >&2
  exit 1
}
stop() { kill "$server"; wait "$server" 2>/dev/null || true; }

echo "## continuous batching (max batch 8)"
serve --max-batch-size 8
"$bin/loadgen" --url "$url" --requests 2 --concurrency 1 --stream --ignore-eos --max-new-tokens 8 >/dev/null
for c in 1 4 8 16; do
  echo "### concurrency $c"
  "$bin/loadgen" --url "$url" --requests $((c * 2 > 4 ? c * 2 : 4)) --concurrency "$c" --stream \
    --ignore-eos --max-new-tokens 32
done
stop

image=models/examples/front_camera.jpg
audio=models/examples/turn_left_speed_up.wav
for mb in 256 0; do
  echo "## prefix cache ${mb} MiB: the same camera frame and command, one at a time"
  serve --prefix-cache-mb "$mb"
  "$bin/loadgen" --url "$url" --requests 5 --concurrency 1 --stream --ignore-eos \
    --max-new-tokens 4 --image "$image" --audio "$audio"
  curl -s "$url/metrics" | grep -E '^echovla_prefix_cache' || true
  stop
done
