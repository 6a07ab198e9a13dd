#!/usr/bin/env bash
# The playground page in a real browser: Debian's Chromium, headless, driven by playwright-core
# (tests/browser/playground.mjs) against `echovla serve` on the default model (EchoVLA-mini).
#
#   scripts/browser-test.sh [--update-screenshot]
#
# Installs what is missing (the `chromium` Debian package when run as root, playwright-core from
# tests/browser/package-lock.json — no browser download), builds the release binary, starts the
# server on a free port, runs the steps, stops the server. Results: target/browser/results.json and
# screenshots; --update-screenshot copies the desktop one to docs/playground.png for the README.
# Not in CI (it needs a browser from the system's package manager); recorded in docs/playground.md.
set -euo pipefail
cd "$(dirname "$0")/.."
out=target/browser
update=0
[[ "${1:-}" == "--update-screenshot" ]] && update=1

# Debian's /usr/bin/chromium is a wrapper script; the browser itself is /usr/lib/chromium/chromium.
find_chromium() {
  for c in /usr/lib/chromium/chromium /usr/bin/chromium; do [[ -x $c ]] && { echo "$c"; return; }; done
}
chromium_bin=$(find_chromium)
if [[ -z "$chromium_bin" ]]; then
  if [[ $(id -u) -eq 0 ]] && command -v apt-get >/dev/null; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core
    chromium_bin=$(find_chromium)
  else
    echo "browser-test: Chromium not found; install the Debian package: apt-get install chromium" >&2
    exit 1
  fi
fi
command -v node >/dev/null || { echo "browser-test: node (>= 18) is needed" >&2; exit 1; }
(cd tests/browser && npm ci --no-audit --no-fund --silent)

cargo build --release --quiet
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])' 2>/dev/null || echo 18931)
mkdir -p "$out"
target/release/echovla serve --port "$port" > "$out/serve.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
for _ in $(seq 1 120); do
  curl -sf "http://127.0.0.1:$port/ready" >/dev/null && break
  kill -0 $server 2>/dev/null || { echo "browser-test: the server exited:" >&2; cat "$out/serve.log" >&2; exit 1; }
  sleep 0.5
done

# A second server with an API key: the page must carry it (a WebSocket subprotocol).
key_port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])' 2>/dev/null || echo 18932)
key=browser-test-$RANDOM$RANDOM
ECHOVLA_API_KEY=$key target/release/echovla serve --port "$key_port" > "$out/serve-keyed.log" 2>&1 &
keyed=$!
trap 'kill $server $keyed 2>/dev/null || true' EXIT
for _ in $(seq 1 120); do
  curl -sf -H "Authorization: Bearer $key" "http://127.0.0.1:$key_port/ready" >/dev/null && break
  sleep 0.5
done

example=models/echovla-mini/examples
"$chromium_bin" --version || true
node tests/browser/playground.mjs --url "http://127.0.0.1:$port" --chromium "$chromium_bin" \
  --image "$example/front_camera.jpg" --wav "$example/turn_left_urgent.wav" --out "$out" \
  --keyed-url "http://127.0.0.1:$key_port" --key "$key"
if [[ $update -eq 1 ]]; then
  cp "$out/playground.png" docs/playground.png
  echo "browser-test: docs/playground.png updated"
fi
