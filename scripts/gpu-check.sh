#!/usr/bin/env bash
# The GPU check of issue 17, one command on a GPU host (no network, ≤ 8 min): looks at the host
# (nvidia-smi, ldconfig -p), finds the CUDA 13 libraries the prebuilt binary needs, and runs
# examples/gpu_check, which writes the JSON report (docs/cuda.md says what it measures).
#
#   scripts/gpu-check.sh                       # cuda:0, report in $OUT (or .cache/gpu-check/)
#   scripts/gpu-check.sh --device cpu --speed-config tests/fixtures/models/tiny-omni
#
# Run from the repository root of a checkout with the binary built by scripts/build-cuda.sh in
# .cache/target-cuda/release/ (GPU_CHECK_BIN overrides; with --device cpu and no CUDA binary, the
# CPU build's target/release/examples/gpu_check is used). Extra arguments go to gpu_check.
# Libraries: the bundle next to the binary (release/lib, found through its rpath) when present,
# else the first folder holding libcublas.so.13 among CUDA_LIB_DIRS, the ldconfig cache, the usual
# toolkit folders and Python wheels (nvidia/cu13/lib).
set -uo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
REPORT_DIR="${OUT:-$ROOT/.cache/gpu-check}"
mkdir -p "$REPORT_DIR"
REPORT="$REPORT_DIR/gpu-check.json"
LOG="$REPORT_DIR/gpu-check.log"
TIME_LIMIT_S="${GPU_CHECK_TIMEOUT_S:-460}"
exec > >(tee -a "$LOG") 2>&1

device=cuda
rest=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --device) device="${2:-cuda}"; shift 2 || shift ;;
    --device=*) device="${1#--device=}"; shift ;;
    *) rest+=("$1"); shift ;;
  esac
done

echo "== gpu-check $(date -u +%FT%TZ) device=$device root=$ROOT"
echo "== nvidia-smi"
nvidia-smi 2>&1 | tee "$REPORT_DIR/nvidia-smi.txt" || echo "(nvidia-smi failed)"
echo "== ldconfig -p (CUDA)"
(ldconfig -p 2>/dev/null || /sbin/ldconfig -p 2>/dev/null) \
  | grep -E 'libcuda\.|libcudart|libcublas|libcurand|libnvrtc' | tee "$REPORT_DIR/ldconfig.txt" || true

BIN="${GPU_CHECK_BIN:-$ROOT/.cache/target-cuda/release/examples/gpu_check}"
if [[ ! -x "$BIN" && "$device" == cpu ]]; then
  BIN="$ROOT/target/release/examples/gpu_check"
fi
if [[ ! -x "$BIN" ]]; then
  echo "no gpu_check binary at $BIN: run scripts/build-cuda.sh (or cargo build --release --example gpu_check for cpu)"
  printf '{"ok": false, "error": "no gpu_check binary at %s"}\n' "$BIN" > "$REPORT"
  exit 2
fi

# Where libcublas.so.13 & co come from, when the bundle is not beside the binary.
bundle="$(dirname "$BIN")/../lib"
if [[ "$device" != cpu && ! -e "$bundle/libcublas.so.13" ]]; then
  candidates=()
  [[ -n "${CUDA_LIB_DIRS:-}" ]] && IFS=: read -r -a candidates <<< "$CUDA_LIB_DIRS"
  from_ldconfig="$( (ldconfig -p 2>/dev/null || true) | sed -n 's/.*libcublas\.so\.13 .*=> \(.*\)/\1/p' | head -1)"
  [[ -n "$from_ldconfig" ]] && candidates+=("$(dirname "$from_ldconfig")")
  candidates+=(/usr/local/cuda/lib64 /usr/local/cuda-13*/lib64 /usr/local/cuda/targets/x86_64-linux/lib
    /usr/lib/x86_64-linux-gnu /opt/conda/lib)
  for sp in /usr/lib/python3*/site-packages /usr/local/lib/python3*/dist-packages \
    /usr/local/lib/python3*/site-packages /opt/conda/lib/python3*/site-packages \
    "$HOME"/.local/lib/python3*/site-packages; do
    candidates+=("$sp/nvidia/cu13/lib" "$sp/nvidia/cublas/lib")
  done
  libdir=""
  for d in "${candidates[@]}"; do
    if [[ -e "$d/libcublas.so.13" ]]; then libdir="$d"; break; fi
  done
  if [[ -n "$libdir" ]]; then
    echo "== CUDA 13 libraries from the host: $libdir"
    extra="$libdir"
    for lib in libcurand.so.10 libnvrtc.so.13 libcudart.so.13; do
      if [[ ! -e "$libdir/$lib" ]]; then
        for d in "${candidates[@]}"; do
          if [[ -e "$d/$lib" ]]; then extra="$extra:$d"; break; fi
        done
      fi
    done
    export LD_LIBRARY_PATH="$extra${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  else
    echo "== no libcublas.so.13 on this host and no bundle beside the binary"
  fi
fi
echo "== ldd $BIN"
ldd "$BIN" 2>&1 | tee "$REPORT_DIR/ldd.txt"
if ldd "$BIN" 2>/dev/null | grep -q 'not found'; then
  missing="$(ldd "$BIN" | sed -n 's/^\s*\(\S*\) => not found/\1/p' | tr '\n' ' ')"
  echo "missing libraries: $missing"
  printf '{"ok": false, "error": "missing shared libraries: %s", "see": "ldd.txt, ldconfig.txt, nvidia-smi.txt"}\n' \
    "$missing" > "$REPORT"
  exit 3
fi

echo "== gpu_check (time limit ${TIME_LIMIT_S} s)"
start=$(date +%s)
timeout --signal=TERM --kill-after=10 "$TIME_LIMIT_S" "$BIN" --device "$device" --out "$REPORT" --root "$ROOT" "${rest[@]}"
rc=$?
echo "== gpu_check exited $rc after $(( $(date +%s) - start )) s; report: $REPORT"
exit $rc
