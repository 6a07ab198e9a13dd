#!/usr/bin/env bash
# Three echovla replicas (the built-in demo model) and nginx with deploy/nginx/echovla.conf, all on
# 127.0.0.1 only, then, with the project's loadgen and a WebSocket client:
#   1. requests spread over all replicas (counted on each replica's /metrics),
#   2. streamed plans (SSE) come through unbuffered, and a 429 comes through with Retry-After,
#   3. WebSocket driving sessions work through the proxy, each car's sessions on one replica,
#   4. a replica stopped mid-run: SIGTERM (a Kubernetes stop: it drains) and SIGKILL (a crash),
#      with whole and with streamed responses: which requests succeed, which get an error,
#   5. with every replica gone, the proxy's own 503 with Retry-After.
# Everything it starts it stops (trap on EXIT); every wait is bounded in tries and time.
#
#   deploy/nginx/run-local.sh            # needs nginx (apt-get install -y nginx), python3, cargo
#   BASE_PORT=28180 KEEP=1 deploy/nginx/run-local.sh   # other ports; keep the run directory (logs)
#
# Exits non-zero if a check fails. The output of a run is recorded in docs/deploy.md.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
BASE_PORT=${BASE_PORT:-18180}
PROXY_PORT=$BASE_PORT
REPLICA_PORTS=($((BASE_PORT + 1)) $((BASE_PORT + 2)) $((BASE_PORT + 3)))
QUEUE_CAPACITY=${QUEUE_CAPACITY:-4}
DRAIN_S=${DRAIN_S:-15}
VENV=${VENV:-$repo/target/deploy-venv}
WEBSOCKETS_VERSION=17.4
BIN=$repo/target/release
IMAGE=$repo/models/examples/front_camera.jpg
AUDIO=$repo/models/examples/turn_left_speed_up.wav
proxy=http://127.0.0.1:$PROXY_PORT

run=$(mktemp -d /tmp/echovla-nginx.XXXXXX)
declare -A replica_pid=()
nginx_pid=""
failures=0

log() { printf '\n== %s\n' "$*"; }
fail() {
    echo "FAIL: $*"
    failures=$((failures + 1))
}

stop_pid() { # pid: TERM, up to 30 s, then KILL
    local pid=$1
    kill -0 "$pid" 2>/dev/null || return 0
    kill -TERM "$pid" 2>/dev/null || true
    for _ in $(seq 1 60); do
        kill -0 "$pid" 2>/dev/null || return 0
        sleep 0.5
    done
    kill -KILL "$pid" 2>/dev/null || true
}

cleanup() {
    local rc=$?
    [[ -n $nginx_pid ]] && stop_pid "$nginx_pid"
    for i in "${!replica_pid[@]}"; do stop_pid "${replica_pid[$i]}"; done
    wait 2>/dev/null || true
    if [[ ${KEEP:-0} == 1 ]]; then echo "logs kept in $run"; else rm -rf "$run"; fi
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

port_in_use() { (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }

wait_http() { # url status tries: poll every 0.5 s
    local url=$1 want=$2 tries=$3
    for _ in $(seq 1 "$tries"); do
        [[ $(curl -s -o /dev/null -w '%{http_code}' --max-time 2 "$url") == "$want" ]] && return 0
        sleep 0.5
    done
    return 1
}

start_replica() { # index 0..2
    local i=$1 port=${REPLICA_PORTS[$1]}
    "$BIN/echovla" serve --host 127.0.0.1 --port "$port" --queue-capacity "$QUEUE_CAPACITY" \
        --drain-timeout-s "$DRAIN_S" >>"$run/replica-$((i + 1)).log" 2>&1 &
    replica_pid[$i]=$!
    wait_http "http://127.0.0.1:$port/ready" 200 240 || {
        echo "replica $((i + 1)) on :$port did not become ready; its log:"
        tail -20 "$run/replica-$((i + 1)).log"
        exit 1
    }
}

# Requests /v1/plan answered 200 by the replica on `port`, from its own /metrics.
plans_ok() {
    curl -s --max-time 5 "http://127.0.0.1:$1/metrics" |
        awk '/^echovla_http_requests_total\{/ && /route="\/v1\/plan"/ && /status="200"/ {s += $NF} END {print s + 0}'
}

snapshot() { for p in "${REPLICA_PORTS[@]}"; do plans_ok "$p"; done; }

# Prints the per-replica difference of two snapshots ("r1(:PORT)=N …"); sets $spread_min (call it
# directly, not in $(…), or the variable is lost with the subshell).
per_replica() {
    local -a before=($1) after=($2)
    local out="" i d
    spread_min=1000000000
    for i in 0 1 2; do
        d=$((after[i] - before[i]))
        out+="r$((i + 1))(:${REPLICA_PORTS[$i]})=$d "
        ((d < spread_min)) && spread_min=$d
    done
    echo "$out"
}

loadgen() { # args…: loadgen --json through the proxy, summary on stdout
    "$BIN/loadgen" --url "$proxy" --json --timeout-s 120 "$@"
}

statuses() { python3 -c 'import json,sys; s=json.load(sys.stdin); print(json.dumps(s["statuses"], sort_keys=True), "req/s %.1f" % s["requests_per_s"], "latency p50 %.0f ms p99 %.0f ms" % (s["latency_ms"]["p50"], s["latency_ms"]["p99"]), "ttft p50 %.0f ms" % s["ttft_ms"]["p50"] if s["stream"] else "")'; }

count_status() { # file status → how many requests of the loadgen summary had that status
    python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["statuses"].get(sys.argv[2], 0))' "$1" "$2"
}

# ---------------------------------------------------------------------------------------------
log "setup ($(date -u +%FT%TZ), $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg))"
command -v nginx >/dev/null || { echo "nginx not found: apt-get update && apt-get install -y nginx"; exit 1; }
echo "nginx: $(nginx -v 2>&1)"
for p in "$PROXY_PORT" "${REPLICA_PORTS[@]}"; do
    if port_in_use "$p"; then echo "127.0.0.1:$p is in use; set BASE_PORT"; exit 1; fi
done
if [[ ! -x $BIN/echovla || ! -x $BIN/loadgen ]]; then
    (cd "$repo" && cargo build --release --bin echovla --bin loadgen)
fi
if ! "$VENV/bin/python" -c "import websockets; assert websockets.__version__ == '$WEBSOCKETS_VERSION'" 2>/dev/null; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet "websockets==$WEBSOCKETS_VERSION"
fi

log "3 replicas (demo model, --queue-capacity $QUEUE_CAPACITY, --drain-timeout-s $DRAIN_S) on 127.0.0.1:${REPLICA_PORTS[*]}"
for i in 0 1 2; do start_replica "$i"; done
echo "all ready"

# The shipped config, with the run's listen address and log; the replicas' ports in the include.
sed -e "s#^    listen 127.0.0.1:8080;#    listen 127.0.0.1:$PROXY_PORT;#" \
    -e "s#/var/log/nginx/echovla-access.log#$run/access.log#" "$here/echovla.conf" >"$run/echovla.conf"
grep -q "listen 127.0.0.1:$PROXY_PORT;" "$run/echovla.conf" && grep -q "$run/access.log" "$run/echovla.conf" ||
    { echo "echovla.conf: listen/access_log lines not found"; exit 1; }
for p in "${REPLICA_PORTS[@]}"; do echo "server 127.0.0.1:$p max_fails=1 fail_timeout=5s;"; done >"$run/echovla-replicas.conf"
mkdir -p "$run/tmp"
user_line=""
[[ $(id -u) == 0 ]] && user_line="user root;" # workers write the run's temp files
cat >"$run/nginx.conf" <<EOF
$user_line
worker_processes 1;
error_log $run/error.log notice;
pid $run/nginx.pid;
events { worker_connections 1024; }
http {
    client_body_temp_path $run/tmp/body;
    proxy_temp_path $run/tmp/proxy;
    fastcgi_temp_path $run/tmp/fastcgi;
    uwsgi_temp_path $run/tmp/uwsgi;
    scgi_temp_path $run/tmp/scgi;
    include $run/echovla.conf;
}
EOF
nginx -t -q -p "$run" -c "$run/nginx.conf"
nginx -p "$run" -c "$run/nginx.conf" -g 'daemon off;' &
nginx_pid=$!
wait_http "$proxy/ready" 200 20 || { echo "nginx did not answer"; cat "$run/error.log"; exit 1; }
echo "nginx on $proxy (pid $nginx_pid)"

# ---------------------------------------------------------------------------------------------
log "1. spread: 60 whole /v1/plan requests at concurrency 6 through the proxy"
before=$(snapshot)
loadgen --requests 60 --concurrency 6 --max-new-tokens 16 >"$run/spread.json"
after=$(snapshot)
echo "loadgen: $(statuses <"$run/spread.json")"
echo -n "answered per replica: "
per_replica "$before" "$after"
[[ $(count_status "$run/spread.json" 200) == 60 ]] || fail "not every request got 200"
((spread_min > 0)) || fail "a replica got no request"

log "1b. request ids: the client's X-Request-Id reaches the replica and comes back"
rid="run-local-$$-$RANDOM"
echoed=$(curl -s -o /dev/null -D - --max-time 30 -H "X-Request-Id: $rid" -H 'Content-Type: application/json' \
    -d '{"prompt": "Turn left.", "options": {"max_new_tokens": 4}}' "$proxy/v1/plan" |
    tr -d '\r' | sed -n 's/^x-request-id: //Ip')
logged_by=$(grep -l "request_id=$rid" "$run"/replica-*.log | xargs -r -n1 basename | tr '\n' ' ')
echo "sent $rid; echoed ${echoed:-nothing}; logged by ${logged_by:-no replica}"
[[ $echoed == "$rid" && -n $logged_by ]] || fail "the request id was lost on the way"

log "1c. eval --server with the three replica URLs (2 requests in flight each), 24 samples"
for k in $(seq 1 24); do
    printf '{"token": "s%d", "image": "%s", "audio": "%s", "trajectory": [[1,0],[2,0],[3,0],[4,0],[5,0],[6,0]]}\n' \
        "$k" "$IMAGE" "$AUDIO"
done >"$run/dataset.jsonl"
urls=$(printf 'http://127.0.0.1:%s,' "${REPLICA_PORTS[@]}")
if "$BIN/echovla" eval --server "${urls%,}" --dataset "$run/dataset.jsonl" --concurrency 2 \
    --timeout-s 60 --results "$run/eval-results.jsonl" --json >"$run/eval.json" 2>"$run/eval.err"; then
    grep 'samples answered' "$run/eval.err"
    python3 -c 'import json,sys; r=json.load(open(sys.argv[1])); print("scored samples:", r["samples"], "problems:", len(r["problems"]))' "$run/eval.json"
    [[ $(grep -c '"error"' "$run/eval-results.jsonl" || true) == 0 ]] || fail "an eval sample failed"
    [[ $(grep -c ' 0 samples answered' "$run/eval.err" || true) == 0 ]] || fail "a replica got no eval sample"
else
    fail "eval --server failed: $(tail -3 "$run/eval.err")"
fi

log "2a. streamed plans (SSE): 30 requests at concurrency 6, 32 tokens each; then one of 256 tokens, timed"
loadgen --requests 30 --concurrency 6 --stream --max-new-tokens 32 --ignore-eos >"$run/stream.json"
echo "loadgen: $(statuses <"$run/stream.json")"
[[ $(count_status "$run/stream.json" 200) == 30 ]] || fail "a streamed request failed"
# Through an unbuffered proxy the first token arrives long before the plan event.
python3 - "$proxy" <<'EOF' || fail "the streamed response was buffered"
import http.client, json, sys, time
host, port = sys.argv[1].removeprefix("http://").split(":")
conn = http.client.HTTPConnection(host, int(port), timeout=60)
body = json.dumps({"prompt": "Turn left.", "options": {"max_new_tokens": 256, "ignore_eos": True}})
started = time.monotonic()
conn.request("POST", "/v1/plan?stream=true", body, {"Content-Type": "application/json"})
response = conn.getresponse()
first = last = None
tokens = 0
for _ in range(100_000):
    line = response.readline()
    if not line:
        break
    if line.startswith(b"event: token"):
        tokens += 1
        first = first or time.monotonic() - started
    if line.startswith(b"event: plan"):
        last = time.monotonic() - started
if first is None or last is None:
    sys.exit(f"no token or no plan event ({tokens} token events)")
print(f"{tokens} token events; first after {first * 1e3:.0f} ms, plan event after {last * 1e3:.0f} ms")
sys.exit(0 if first < 0.5 * last else 1)
EOF

log "2b. overload: 60 requests at concurrency 40 (3 replicas x queue $QUEUE_CAPACITY); a 429 through the proxy"
loadgen --requests 60 --concurrency 40 --max-new-tokens 64 --ignore-eos >"$run/overload.json" &
overload=$!
sleep 0.5
# 20 more requests at once while the replicas are full: some must come back 429, each with Retry-After.
probe_pids=()
for k in $(seq 1 20); do
    curl -s -o /dev/null -D "$run/probe-$k.headers" --max-time 30 -H 'Content-Type: application/json' \
        -d '{"prompt": "Turn left.", "options": {"max_new_tokens": 8}}' "$proxy/v1/plan" &
    probe_pids+=($!)
done
wait "${probe_pids[@]}" || true
wait "$overload"
echo "loadgen: $(statuses <"$run/overload.json")"
mapfile -t refused < <(grep -l '^HTTP/1.1 429' "$run"/probe-*.headers || true)
missing=0
for f in "${refused[@]}"; do grep -qi '^retry-after:' "$f" || missing=$((missing + 1)); done
echo "20 probes at once: ${#refused[@]} answered 429, $missing of those without Retry-After"
if ((${#refused[@]} > 0)); then
    echo "a 429 through the proxy: $(head -1 "${refused[0]}" | tr -d '\r'); $(grep -i '^retry-after:' "${refused[0]}" | tr -d '\r')"
fi
((${#refused[@]} > 0 && missing == 0)) || fail "no 429, or a 429 without Retry-After"

# ---------------------------------------------------------------------------------------------
log "3. WebSocket sessions through the proxy: 9 cars x 2 sessions (reconnect as the same car), 512 tokens"
ws_from=$(wc -l <"$run/access.log")
if "$VENV/bin/python" "$here/ws_session.py" --url "ws://127.0.0.1:$PROXY_PORT/v1/stream" \
    --cars 9 --sessions-per-car 2 --image "$IMAGE" --audio "$AUDIO" >"$run/ws.jsonl"; then
    :
else
    fail "a WebSocket session failed"
fi
cat "$run/ws.jsonl"
echo "replica per car (nginx access log):"
tail -n +"$((ws_from + 1))" "$run/access.log" | grep 'GET /v1/stream' |
    sed -E 's/.* upstream=\[([^]]*)\].* car=(.*)$/\2 \1/' | sort | uniq -c | tee "$run/ws-affinity.txt"
cars=$(awk '{print $2}' "$run/ws-affinity.txt" | sort -u | wc -l)
rows=$(wc -l <"$run/ws-affinity.txt")
[[ $cars == 9 && $rows == 9 ]] || fail "a car's sessions went to more than one replica"

# ---------------------------------------------------------------------------------------------
# A replica stopped while loadgen runs: $1 signal, $2 replica index, loadgen args after.
kill_mid_run() {
    local sig=$1 victim=$2 name=$3
    shift 3
    local from
    from=$(wc -l <"$run/access.log")
    loadgen "$@" >"$run/$name.json" &
    local lg=$!
    sleep 2
    echo "kill -$sig replica $((victim + 1)) (:${REPLICA_PORTS[$victim]}) at $(date -u +%T)"
    kill "-$sig" "${replica_pid[$victim]}"
    wait "$lg"
    echo "loadgen: $(statuses <"$run/$name.json")"
    local retried
    retried=$(tail -n +"$((from + 1))" "$run/access.log" | grep -c 'upstream=\[[^]]*, ' || true)
    echo "requests the proxy sent to a second replica: $retried"
    tail -n +"$((from + 1))" "$run/access.log" | { grep 'upstream=\[[^]]*, ' || true; } | head -3 | sed 's/^/  /'
    wait "${replica_pid[$victim]}" 2>/dev/null || true
    if [[ $sig == TERM ]]; then
        # The jobs the replica finished between SIGTERM and its exit (its worker's log lines; a
        # streamed response's request line is logged at its head, before the drain).
        awk '/shutting down: draining/ {n = 0; t0 = substr($1, 12, 12); on = 1}
             on && /engine::worker: done tokens=/ {n++}
             on && /server stopped/ {printf "  replica %d: %d jobs finished while draining (%s to %s)\n", v, n, t0, substr($1, 12, 12); on = 0}' \
            v=$((victim + 1)) "$run/replica-$((victim + 1)).log"
    fi
}

log "4a. SIGTERM (as Kubernetes stops a pod) mid-run: 90 whole requests of 192 tokens at concurrency 6"
kill_mid_run TERM 1 term-whole --requests 90 --concurrency 6 --max-new-tokens 192 --ignore-eos
[[ $(count_status "$run/term-whole.json" 200) == 90 ]] || fail "a request was lost while a replica drained"
start_replica 1
sleep 6 # past fail_timeout: the proxy sends to the restarted replica again

log "4b. SIGKILL (a crash) mid-run: 150 whole requests at concurrency 6"
kill_mid_run KILL 2 kill-whole --requests 150 --concurrency 6 --max-new-tokens 16
[[ $(count_status "$run/kill-whole.json" 200) == 150 ]] || fail "a whole request was lost with the killed replica"
start_replica 2
sleep 6

log "4c. SIGKILL mid-run, streamed: 120 streamed requests at concurrency 6, 64 tokens"
kill_mid_run KILL 0 kill-stream --requests 120 --concurrency 6 --stream --max-new-tokens 64 --ignore-eos
cut=$(count_status "$run/kill-stream.json" 0)
ok=$(count_status "$run/kill-stream.json" 200)
echo "streams cut by the crash (client sees a broken response, status 0 in loadgen): $cut; complete: $ok"
[[ $((cut + ok)) == 120 ]] || fail "a streamed request ended other than complete or visibly cut"
start_replica 0
sleep 6

log "4d. SIGTERM mid-run, streamed: 90 streamed requests of 192 tokens at concurrency 6"
kill_mid_run TERM 2 term-stream --requests 90 --concurrency 6 --stream --max-new-tokens 192 --ignore-eos
[[ $(count_status "$run/term-stream.json" 200) == 90 ]] || fail "a streamed request was lost while a replica drained"

log "5. every replica stopped: the proxy's own answer"
for i in 0 1 2; do stop_pid "${replica_pid[$i]}"; done
answer=$(curl -s -D "$run/gone.headers" --max-time 10 -H 'Content-Type: application/json' \
    -d '{"prompt": "Turn left."}' "$proxy/v1/plan")
status=$(head -1 "$run/gone.headers" | tr -d '\r')
retry=$(grep -i '^retry-after:' "$run/gone.headers" | tr -d '\r' || true)
echo "$status; $retry; $answer"
[[ $status == *" 503 "* && -n $retry ]] || fail "no 503 with Retry-After from the proxy"

log "summary"
if ((failures > 0)); then
    echo "$failures check(s) failed"
    exit 1
fi
echo "all checks passed"
