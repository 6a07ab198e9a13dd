#!/usr/bin/env bash
# Peers side by side (issue 12), in one run on this machine:
#  1. transformers and echovla on the same mid thinker checkpoint (12 × 1024 decoder, 151k vocabulary,
#     8 × 640 vision, 8 × 512 audio; random weights) and the same plan request (a camera JPEG, a speech
#     WAV, echovla's driving prompt): encoders + prefill, TTFT, f32 decode tok/s, peak RSS. transformers
#     gets the very tensors echovla built (`echovla plan --dump`), its own preprocessing timed and checked
#     against them; echovla runs as `echovla serve` (prefix cache off, one warm-up request on mirrored
#     media so the encoder cache misses). Both after one warm-up request, both with $THREADS threads.
#  2. llama.cpp (llama-cpp-python), echovla and transformers decoding from the same text prompt ids on
#     the same decoder (the thinker's decoder weights as a Qwen2ForCausalLM → GGUF): f32, Q8_0, Q4_K
#     (pure: every matrix in Q4_K, as echovla's q4k) and Q4_K_M (llama.cpp's mix), tok/s of the decode.
# It prints two tables (also saved to $PEERS_DATA/table.md) from the JSON files each step writes there.
#
#   scripts/bench-peers.sh --setup   once: the two Python venvs under $PEERS_DATA (pinned:
#                                    benches/peers/requirements*.txt; llama.cpp compiles, ~30 min)
#   scripts/bench-peers.sh           the run (~10 min on a quiet 2-core machine; checkpoints are
#                                    made the first time, ~3 GB under $PEERS_DATA)
# Environment: PEERS_DATA (target/peers), THREADS (2), NEW_TOKENS (32, plan request),
#   DECODE_TOKENS (64, decode table), PEERS_ONLY (plan | decode: one part), PEERS_PORT (18765),
#   PEERS_LOADGEN (1: then scripts/bench-serving.sh on the same checkpoint, loadgen's summaries),
#   TRANSFORMERS_PY, LLAMA_PY (the venvs' pythons), LLAMA_SRC (the llama-cpp-python sdist, unpacked),
#   CONVERT_PYTHONPATH (extra modules for convert_hf_to_gguf.py), IMAGE, AUDIO (the inputs).
# Needs curl and jq. On a machine that trains or builds at the same time the figures are not
# meaningful (run `uptime` first).
set -euo pipefail
cd "$(dirname "$0")/.."

D=$(mkdir -p "${PEERS_DATA:-target/peers}" && cd "${PEERS_DATA:-target/peers}" && pwd)
THREADS=${THREADS:-2}
NEW_TOKENS=${NEW_TOKENS:-32}
DECODE_TOKENS=${DECODE_TOKENS:-64}
PORT=${PEERS_PORT:-18765}
IMAGE=${IMAGE:-models/echovla-mini/examples/front_camera.jpg}
AUDIO=${AUDIO:-models/echovla-mini/examples/turn_left_urgent.wav}
TRANSFORMERS_PY=${TRANSFORMERS_PY:-$D/venv-transformers/bin/python}
LLAMA_PY=${LLAMA_PY:-$D/venv-llama/bin/python}
LLAMA_VERSION=0.3.36
LLAMA_SRC=${LLAMA_SRC:-$D/llama-src/llama_cpp_python-$LLAMA_VERSION}
# CPU only. Not GGML_NATIVE: -march=native here turns on ggml's AMX kernels, which crash in
# ldtilecfg on this machine (its CPU lists amx_int8); every AVX-512 extension it has stays on.
LLAMA_CMAKE_ARGS="-DGGML_NATIVE=OFF -DGGML_AVX=ON -DGGML_AVX2=ON -DGGML_BMI2=ON -DGGML_FMA=ON -DGGML_F16C=ON \
-DGGML_AVX_VNNI=ON -DGGML_AVX512=ON -DGGML_AVX512_VBMI=ON -DGGML_AVX512_VNNI=ON -DGGML_AVX512_BF16=ON \
-DGGML_AMX_TILE=OFF -DGGML_AMX_INT8=OFF -DGGML_AMX_BF16=OFF -DGGML_CUDA=OFF -DGGML_METAL=OFF \
-DGGML_VULKAN=OFF -DGGML_BLAS=OFF -DLLAVA_BUILD=OFF -DLLAMA_CURL=OFF -DLLAMA_BUILD_TESTS=OFF \
-DLLAMA_BUILD_EXAMPLES=OFF"

say() { echo "== $*" >&2; }

setup() {
  say "transformers venv: $D/venv-transformers"
  python3 -m venv "$D/venv-transformers"
  "$D/venv-transformers/bin/pip" install -q -r benches/peers/requirements.txt
  "$D/venv-transformers/bin/pip" install -q --no-deps torchvision==0.29.2
  say "llama.cpp venv: $D/venv-llama (llama-cpp-python $LLAMA_VERSION from source)"
  python3 -m venv "$D/venv-llama"
  "$D/venv-llama/bin/pip" install -q -r benches/peers/requirements-llama.txt
  mkdir -p "$D/llama-src"
  "$D/venv-llama/bin/pip" download -q --no-deps --no-build-isolation --no-binary llama-cpp-python \
    "llama-cpp-python==$LLAMA_VERSION" -d "$D/llama-src"
  tar xzf "$D/llama-src/llama_cpp_python-$LLAMA_VERSION.tar.gz" -C "$D/llama-src"
  CMAKE_ARGS="$LLAMA_CMAKE_ARGS" CMAKE_BUILD_PARALLEL_LEVEL=$THREADS "$D/venv-llama/bin/pip" install -q \
    --no-build-isolation --no-deps "$D/llama-src/llama_cpp_python-$LLAMA_VERSION.tar.gz"
}

if [ "${1:-}" = "--setup" ]; then
  setup
  exit 0
fi

export RAYON_NUM_THREADS=$THREADS OMP_NUM_THREADS=$THREADS
printf '{"date": "%s", "loadavg": "%s"}\n' "$(date -u '+%Y-%m-%d %H:%M UTC')" \
  "$(cut -d' ' -f1-3 /proc/loadavg)" > "$D/started.json"
ECHOVLA=target/release/echovla

say "building echovla"
cargo build --release --quiet --bin echovla

if [ ! -f "$D/thinker/model.safetensors" ]; then
  if [ ! -f "$D/mid-src/config.json" ]; then
    say "the mid config and tokenizer (cargo bench --bench load_memory -- $D/mid-src)"
    cargo bench --quiet --bench load_memory -- "$D/mid-src" >&2
  fi
  say "checkpoints: $D/thinker (thinker-only) and $D/qwen2 (its decoder as Qwen2ForCausalLM)"
  "$TRANSFORMERS_PY" benches/peers/make_checkpoints.py "$D/mid-src" "$D"
fi
"$TRANSFORMERS_PY" benches/peers/warmup_media.py "$IMAGE" "$AUDIO" "$D"

TEXT_PROMPT="Describe the road ahead."
say "echovla's inputs and outputs for the peers (--dump)"
$ECHOVLA plan --model "$D/thinker" --image "$IMAGE" --audio "$AUDIO" --max-new-tokens "$NEW_TOKENS" \
  --ignore-eos --constrain none --json --dump "$D/plan-dump.safetensors" > /dev/null
$ECHOVLA generate --model "$D/thinker" --prompt "$TEXT_PROMPT" --max-new-tokens "$DECODE_TOKENS" \
  --ignore-eos --json --dump "$D/text-dump.safetensors" > /dev/null

plan_part() {
  say "echovla serve: warm-up request, then the measured one"
  $ECHOVLA serve --model "$D/thinker" --port "$PORT" --prefix-cache-mb 0 --request-timeout-s 1800 \
    --no-playground 2> "$D/serve.log" &
  SERVER_PID=$!
  local pid=$SERVER_PID
  trap 'kill $SERVER_PID 2> /dev/null || true' EXIT
  for _ in $(seq 600); do
    curl -sf "http://127.0.0.1:$PORT/ready" > /dev/null && break
    kill -0 $pid 2> /dev/null || { cat "$D/serve.log" >&2; exit 1; }
    sleep 0.5
  done
  body() {
    jq -n --rawfile image <(base64 -w0 "$1") --rawfile audio <(base64 -w0 "$2") --argjson n "$3" \
      '{image: $image, audio: $audio, options: {max_new_tokens: $n, ignore_eos: true, constrain_cot: false}}'
  }
  body "$D/warmup.jpg" "$D/warmup.wav" 2 > "$D/warmup-body.json"
  body "$IMAGE" "$AUDIO" "$NEW_TOKENS" > "$D/plan-body.json"
  for b in warmup plan; do
    curl -sf -H 'Content-Type: application/json' --data-binary "@$D/$b-body.json" \
      "http://127.0.0.1:$PORT/v1/plan" > "$D/echovla-$b-response.json"
  done
  local hwm
  hwm=$(awk '/^VmHWM:/ {print $2 * 1024}' "/proc/$pid/status")
  kill $pid
  wait $pid 2> /dev/null || true
  trap - EXIT
  jq --argjson rss "$hwm" '{timings, usage, peak_rss_bytes: $rss}' "$D/echovla-plan-response.json" \
    > "$D/echovla-plan.json"

  say "transformers: the same request (and the text decode of table 2)"
  "$TRANSFORMERS_PY" benches/peers/transformers_peer.py --model "$D/thinker" --image "$IMAGE" \
    --audio "$AUDIO" --dump "$D/plan-dump.safetensors" --warmup-image "$D/warmup.jpg" \
    --warmup-audio "$D/warmup.wav" --new-tokens "$NEW_TOKENS" --threads "$THREADS" \
    --out "$D/transformers.json" --text-dump "$D/text-dump.safetensors" \
    --text-new-tokens "$DECODE_TOKENS" --text-out "$D/transformers-text.json" 2> "$D/transformers.log" \
    || { tail -20 "$D/transformers.log" >&2; exit 1; }
  grep '^transformers' "$D/transformers.log" >&2 || true
}

decode_part() {
  for q in f32 q8_0 q4k; do
    say "echovla decode, $q"
    local quant=()
    [ "$q" = f32 ] || quant=(--quant "$q")
    $ECHOVLA generate --model "$D/thinker" "${quant[@]}" --prompt "$TEXT_PROMPT" \
      --max-new-tokens "$DECODE_TOKENS" --ignore-eos --json > "$D/echovla-decode-$q.json"
  done
  local gguf=$D/gguf
  if [ ! -f "$gguf/mid-f32.gguf" ]; then
    say "GGUF: convert_hf_to_gguf.py (llama-cpp-python $LLAMA_VERSION's llama.cpp)"
    mkdir -p "$gguf"
    PYTHONPATH="$LLAMA_SRC/vendor/llama.cpp/gguf-py${CONVERT_PYTHONPATH:+:$CONVERT_PYTHONPATH}" \
      "$TRANSFORMERS_PY" "$LLAMA_SRC/vendor/llama.cpp/convert_hf_to_gguf.py" "$D/qwen2" --outtype f32 \
      --outfile "$gguf/mid-f32.gguf" 2> "$D/convert.log" || { tail -20 "$D/convert.log" >&2; exit 1; }
  fi
  if [ ! -f "$gguf/mid-q4_k.gguf" ]; then
    say "GGUF: quantize to Q8_0, Q4_K_M, Q4_K (pure)"
    "$LLAMA_PY" benches/peers/llama_decode.py quantize "$gguf/mid-f32.gguf" "$gguf" \
      --threads "$THREADS" 2> "$D/quantize.log"
  fi
  for f in f32 q8_0 q4_k q4_k_m; do
    say "llama.cpp decode, $f"
    "$LLAMA_PY" benches/peers/llama_decode.py decode "$gguf/mid-$f.gguf" --dump "$D/text-dump.safetensors" \
      --new-tokens "$DECODE_TOKENS" --threads "$THREADS" --out "$D/llama-$f.json"
  done
}

rm -f "$D"/echovla-plan.json "$D"/transformers*.json "$D"/echovla-decode-*.json "$D"/llama-*.json
[ "${PEERS_ONLY:-plan}" = decode ] || plan_part
[ "${PEERS_ONLY:-decode}" = plan ] || decode_part
python3 benches/peers/table.py "$D" | tee "$D/table.md"
if [ "${PEERS_LOADGEN:-0}" = 1 ]; then
  say "loadgen at concurrency 1, 4, 8, 16 on the same thinker (scripts/bench-serving.sh)"
  scripts/bench-serving.sh "$D/thinker" $((PORT + 1)) | tee "$D/serving.md"
fi
