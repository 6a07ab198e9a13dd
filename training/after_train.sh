#!/usr/bin/env bash
# After train.py: the prompt check, the test split through the server, the fixtures and examples.
#   bash training/after_train.sh [RUN_DIR]   (default training/runs/main; the data in /work/mini-data)
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${1:-training/runs/main}
DATA=${DATA:-/work/mini-data}
PY=${PY:-/work/pyenv/bin/python}
PORT=${PORT:-8093}
$PY training/check_prompt.py --model models/echovla-mini --data "$DATA" --split test --n 3 2>/dev/null | tee "$RUN/check_prompt.txt"
target/release/echovla serve --model models/echovla-mini --host 127.0.0.1 --port "$PORT" 2> /tmp/echovla-mini-serve.log &
SERVER=$!
trap 'kill $SERVER 2>/dev/null || true' EXIT
until curl -sf "http://127.0.0.1:$PORT/ready" > /dev/null; do sleep 1; done
t0=$(date +%s)
$PY training/eval_server.py --server "http://127.0.0.1:$PORT" --dataset "$DATA/test.jsonl" \
    --out "$RUN/test_server.json" --concurrency 2 > "$RUN/test_server_summary.json"
t1=$(date +%s)
target/release/echovla eval --server "http://127.0.0.1:$PORT" --dataset "$DATA/test.jsonl" --concurrency 2 \
    --results "$RUN/test_eval_results.jsonl" > "$RUN/test_eval.md"
t2=$(date +%s)
echo "eval_server ${t1}-${t0}=$((t1 - t0)) s, echovla eval $((t2 - t1)) s" | tee "$RUN/eval_timing.txt"
kill $SERVER; trap - EXIT
$PY training/make_fixtures.py --model models/echovla-mini --data "$DATA" --fixtures tests/fixtures/mini \
    --examples models/echovla-mini/examples --unseen-out "$RUN/unseen" 2>/dev/null | tee "$RUN/fixtures.log"
