#!/usr/bin/env bash
# Builds echovla with candle's CUDA backend against the PyPI toolkit of scripts/cuda-toolkit.sh and
# bundles the CUDA runtime libraries it needs next to the binaries, so a GPU host with only a driver
# (R580+) runs them: .cache/target-cuda/release/{echovla,examples/gpu_check} + lib/.
#
#   scripts/build-cuda.sh             # toolkit (if missing), build, bundle
#   scripts/build-cuda.sh --bundle    # bundle only (after a build)
#
# CUDA_COMPUTE_CAP (default 80): candle-kernels compiles its PTX for compute_$CAP and libmoe.a's
# machine code for sm_$CAP. 80 is chosen on purpose: compute_80 PTX is JIT-compiled by the driver
# for 8.0, 8.6 (3090) and 9.0 (H100/H200) alike, while "90" would give arch-specific compute_90a
# PTX that runs on 9.0 only. libmoe.a (GGUF MoE/mmq kernels, unused by echovla) then has sm_80
# SASS, which runs on 8.x. See docs/cuda.md.
# CUDA_TOOLKIT=13.0 builds with the R580 drivers' compiler (PTX ISA 9.0) instead of 13.5's (9.5),
# for hosts whose driver predates CUDA 13.5 (scripts/cuda-toolkit.sh).
# Other knobs: CARGO_TARGET_DIR (default .cache/target-cuda), CARGO_BUILD_JOBS, NICE (default 19).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$ROOT/.cache/target-cuda}"
OUT="$CARGO_TARGET_DIR/release"

bundle() {
  local lib="$OUT/lib" cuda="$1"
  mkdir -p "$lib"
  # What the binaries were linked against (ldd cannot resolve without a driver: read NEEDED).
  local needed
  needed="$(for b in "$OUT/echovla" "$OUT/examples/gpu_check"; do
    [[ -f "$b" ]] && readelf -d "$b" | sed -n 's/.*NEEDED.*\[\(.*\)\]/\1/p'
  done | sort -u)"
  for so in $needed libcublasLt.so.13; do
    case "$so" in
      libcuda.so.*) ;;  # the driver's own: never bundle (the build linked a stub)
      libcublas*|libcudart*|libcurand*|libnvrtc*)
        cp -L "$cuda/lib/$so" "$lib/$so"
        ;;
    esac
  done
  # nvrtc loads its builtins by soname at run time.
  if compgen -G "$lib/libnvrtc.so.*" >/dev/null; then
    cp -L "$cuda"/lib/libnvrtc-builtins.so.* "$lib/"
  fi
  # Symbols off (in place: cargo keeps its own copy under deps/): the binaries travel.
  for b in "$OUT/echovla" "$OUT/examples/gpu_check"; do
    [[ -f "$b" ]] && strip --strip-unneeded "$b"
  done
  echo "bundled into $lib:" >&2
  ls -l "$lib" >&2
  for b in "$OUT/echovla" "$OUT/examples/gpu_check"; do
    [[ -f "$b" ]] && readelf -d "$b" | grep -E 'RUNPATH|RPATH' >&2 || true
  done
}

CUDA_DIR="$(bash "$ROOT/scripts/cuda-toolkit.sh")"
if [[ "${1:-}" == "--bundle" ]]; then
  bundle "$CUDA_DIR"
  exit 0
fi

export CUDA_HOME="$CUDA_DIR" CUDA_PATH="$CUDA_DIR" CUDA_ROOT="$CUDA_DIR"
export PATH="$CUDA_DIR/bin:$PATH"
# cudarc 0.19.10 knows toolkits up to 13.4 and panics on "13.5": 13.5 builds take the 13.4 bindings.
if [[ "${CUDA_TOOLKIT:-13.5}" == 13.0 ]]; then
  export CUDARC_CUDA_VERSION="${CUDARC_CUDA_VERSION:-13000}"
else
  export CUDARC_CUDA_VERSION="${CUDARC_CUDA_VERSION:-13040}"
fi
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-80}"
# cudaforge (candle-kernels' builder) compiles the 15 libmoe.a files on half the cores by default:
# one at a time on 2 cores. All cores halve that phase.
export CUDAFORGE_THREADS="${CUDAFORGE_THREADS:-$(nproc)}"
# The libcuda.so.1 link stub; the binary loads the host driver's at run time.
export LIBRARY_PATH="$CUDA_DIR/lib/stubs:$CUDA_DIR/lib${LIBRARY_PATH:+:$LIBRARY_PATH}"
# $ORIGIN/lib (binary) and $ORIGIN/../lib (examples/) find the bundled libraries.
export RUSTFLAGS="${RUSTFLAGS:-} -C link-arg=-Wl,-rpath,\$ORIGIN/lib:\$ORIGIN/../lib -C link-arg=-L$CUDA_DIR/lib/stubs"

start=$(date +%s)
echo "build start $(date -u +%FT%TZ) cap=$CUDA_COMPUTE_CAP cuda=$CUDA_DIR target=$CARGO_TARGET_DIR" >&2
nice -n "${NICE:-19}" cargo build --release --features cuda --bin echovla --example gpu_check "$@"
end=$(date +%s)
echo "build done $(date -u +%FT%TZ) in $(( (end - start) / 60 )) min $(( (end - start) % 60 )) s" >&2
bundle "$CUDA_DIR"
ls -l "$OUT/echovla" "$OUT/examples/gpu_check" >&2
du -sh "$OUT/lib" >&2
