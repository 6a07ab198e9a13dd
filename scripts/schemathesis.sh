#!/usr/bin/env bash
# Schema fuzzing of a live `echovla serve` against proto/openapi.yaml (issue 13, point 7).
#
# Installs a pinned schemathesis into .cache/schemathesis-venv (ignored by git), builds and starts
# `echovla serve` on the tiny fixture checkpoint on loopback, runs schemathesis with a bounded number
# of examples per operation and the checks below, and stops the server. Exit status: schemathesis's.
#
#   scripts/schemathesis.sh                  # 100 examples per operation, seed 13
#   MAX_EXAMPLES=300 SEED=7 scripts/schemathesis.sh
#   ECHOVLA_BIN=target/release/echovla scripts/schemathesis.sh   # skip the build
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
# The response checks that apply to this server: no 5xx; status codes, content types, headers and
# bodies as documented; schema-violating requests refused; undocumented methods refused.
# Not `positive_data_acceptance` (schema-valid data must get 2xx): a schema cannot say "the bytes
# of a JPEG" or "a WAV", so schema-valid media are refused (415/422) as documented, and OpenAI
# parameters at values the model cannot honour are documented 422s. Run it alone with
# CHECKS=positive_data_acceptance to see those (docs/reliability.md lists what it found).
CHECKS=${CHECKS:-not_a_server_error,status_code_conformance,content_type_conformance,response_headers_conformance,response_schema_conformance,negative_data_rejection,unsupported_method}

if ! "$VENV/bin/schemathesis" --version 2>/dev/null | grep -q "$SCHEMATHESIS_VERSION"; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet "schemathesis==$SCHEMATHESIS_VERSION"
fi

# ECHOVLA_BIN: an echovla binary already built (e.g. the one `cargo test --release` leaves in
# target/release); otherwise it is built here.
if [ -z "${ECHOVLA_BIN:-}" ]; then
    nice -n 19 cargo build --release --bin echovla
    ECHOVLA_BIN=target/release/echovla
fi
mkdir -p "$OUT"
"$ECHOVLA_BIN" serve --model "$MODEL" --host 127.0.0.1 --port "$PORT" \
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
