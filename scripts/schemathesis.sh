#!/usr/bin/env bash
# Schema fuzzing of a live `echovla serve` against proto/openapi.yaml (issue 13, point 7).
#
# Installs a pinned schemathesis into .cache/schemathesis-venv (ignored by git), builds and starts
# `echovla serve` on the tiny fixture checkpoint on loopback, runs schemathesis with a bounded number
# of examples per operation and the checks below, and stops the server. Exit status: schemathesis's.
#
#   scripts/schemathesis.sh                  # 100 examples per operation, seed 13
#   MAX_EXAMPLES=300 SEED=7 scripts/schemathesis.sh
#
# Reports (JUnit, NDJSON) and the server log go to .cache/schemathesis/. Results are recorded in
# docs/reliability.md.
set -euo pipefail

cd "$(dirname "$0")/.."
SCHEMATHESIS_VERSION=4.32.5
MAX_EXAMPLES=${MAX_EXAMPLES:-100}
SEED=${SEED:-13}
MODEL=${MODEL:-tests/fixtures/models/tiny-omni}
PORT=${PORT:-18313}
VENV=.cache/schemathesis-venv
OUT=.cache/schemathesis
# Every response check schemathesis has that applies to a server without stateful resources or
# auth schemes to probe: no 5xx; status codes, content types, headers and bodies as documented;
# invalid data refused and valid data accepted (4xx only where the spec documents it).
CHECKS=${CHECKS:-not_a_server_error,status_code_conformance,content_type_conformance,response_headers_conformance,response_schema_conformance,negative_data_rejection,positive_data_acceptance,unsupported_method}

if ! "$VENV/bin/schemathesis" --version 2>/dev/null | grep -q "$SCHEMATHESIS_VERSION"; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet "schemathesis==$SCHEMATHESIS_VERSION"
fi

nice -n 19 cargo build --release --bin echovla
mkdir -p "$OUT"
target/release/echovla serve --model "$MODEL" --host 127.0.0.1 --port "$PORT" \
    >"$OUT/serve.log" 2>&1 &
SERVER=$!
trap 'kill "$SERVER" 2>/dev/null || true; wait "$SERVER" 2>/dev/null || true' EXIT

for _ in $(seq 1 600); do
    if curl -fs "http://127.0.0.1:$PORT/ready" >/dev/null; then
        break
    fi
    if ! kill -0 "$SERVER" 2>/dev/null; then
        echo "echovla serve exited; see $OUT/serve.log" >&2
        exit 2
    fi
    sleep 0.2
done
curl -fs "http://127.0.0.1:$PORT/ready" >/dev/null || {
    echo "echovla serve not ready after 120 s; see $OUT/serve.log" >&2
    exit 2
}

"$VENV/bin/schemathesis" run proto/openapi.yaml \
    --url "http://127.0.0.1:$PORT" \
    --checks "$CHECKS" \
    --max-examples "$MAX_EXAMPLES" \
    --seed "$SEED" \
    --workers 1 \
    --request-timeout 120 \
    --suppress-health-check too_slow,data_too_large \
    --continue-on-failure \
    --report junit,ndjson --report-dir "$OUT"
