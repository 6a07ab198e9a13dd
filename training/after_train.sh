#!/usr/bin/env bash
# After train.py: the prompt check, the test split through the server (and where it goes wrong), the fixtures
# and examples.
#   bash training/after_train.sh [RUN_DIR]   (default training/runs/main; the data in $DATA, default /work/mini-data4;
#   the model in $MODEL, default models/echovla-mini; FIXTURES=0 skips step 5, the fixtures and examples)
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${1:-training/runs/main}
DATA=${DATA:-/work/mini-data4}
MODEL=${MODEL:-models/echovla-mini}
PY=${PY:-/work/pyenv/bin/python}
PORT=${PORT:-8093}
$PY training/check_prompt.py --model "$MODEL" --data "$DATA" --split test --n 3 2>/dev/null | tee "$RUN/check_prompt.txt"
target/release/echovla serve --model "$MODEL" --host 127.0.0.1 --port "$PORT" 2> /tmp/echovla-mini-serve.log &
SERVER=$!
trap 'kill $SERVER 2>/dev/null || true' EXIT
until curl -sf "http://127.0.0.1:$PORT/ready" > /dev/null; do sleep 1; done
t0=$(date +%s)
$PY training/eval_server.py --server "http://127.0.0.1:$PORT" --dataset "$DATA/test.jsonl" \
    --out "$RUN/test_server.json" --concurrency 2 > "$RUN/test_server_summary.json"
t1=$(date +%s)
$PY training/error_report.py --dataset "$DATA/test.jsonl" --answers "$RUN/test_server.json" \
    --json "$RUN/error_report.json" > "$RUN/error_report.txt"
target/release/echovla eval --server "http://127.0.0.1:$PORT" --dataset "$DATA/test.jsonl" --concurrency 2 \
    --results "$RUN/test_eval_results.jsonl" > "$RUN/test_eval.md"
t2=$(date +%s)
echo "eval_server ${t1}-${t0}=$((t1 - t0)) s, echovla eval $((t2 - t1)) s" | tee "$RUN/eval_timing.txt"
kill $SERVER; trap - EXIT
[ "${FIXTURES:-1}" = 0 ] && exit 0
$PY training/make_fixtures.py --model "$MODEL" --data "$DATA" --fixtures tests/fixtures/mini \
    --examples models/echovla-mini/examples --unseen-out "$RUN/unseen" 2>/dev/null | tee "$RUN/fixtures.log"
