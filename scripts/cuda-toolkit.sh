#!/usr/bin/env bash
# Puts a CUDA 13 toolkit made of PyPI wheels into .cache/cuda-13.5/ (ignored by git; no system
# install, no root) and prints its path. Idempotent: a finished folder (its .complete stamp holds
# the wheel list) is left alone; a half-made one is rebuilt.
#
# What the wheels hold and why each is needed: docs/cuda.md, and /work/shared/CUDA_NOTES.md where
# the recipe was measured. Override the folder with CUDA_DIR=..., the wheel cache with WHEELS=...
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# 13.5 (default): the newest compiler; its PTX (ISA 9.5) needs a driver that knows CUDA 13.5.
# 13.0: the compiler of the R580 drivers (PTX ISA 9.0), for hosts whose driver predates 13.5.
# Libraries (cuBLAS, cuRAND) are the same for both: CUDA 13 minor-version compatible.
CUDA_TOOLKIT="${CUDA_TOOLKIT:-13.5}"
CUDA_DIR="${CUDA_DIR:-$ROOT/.cache/cuda-$CUDA_TOOLKIT}"
WHEELS="${WHEELS:-$ROOT/.cache/cuda-wheels}"
PIP="${PIP:-python3 -m pip}"

# Pinned: every wheel CUDA 13.x (the -cu12 nvcc wheels carry only ptxas).
case "$CUDA_TOOLKIT" in
  13.5)
    PACKAGES=(
      nvidia-cuda-nvcc==13.5.37     # nvcc, cudafe++, fatbinary, nvlink, ptxas
      nvidia-nvvm==13.5.37          # cicc and libdevice, which nvcc calls
      nvidia-cuda-runtime==13.5.37  # libcudart, cuda.h, cuda_runtime.h
      nvidia-cuda-crt==13.5.37      # crt/host_config.h & co
      nvidia-cuda-cccl==13.3.5.0.6  # cub/thrust/libcu++ headers (candle-kernels includes cub)
      nvidia-cuda-nvrtc==13.5.79    # libnvrtc (cudarc links it)
    ) ;;
  13.0)
    PACKAGES=(
      nvidia-cuda-nvcc==13.0.88
      nvidia-nvvm==13.0.88
      nvidia-cuda-runtime==13.0.96
      nvidia-cuda-crt==13.0.88
      nvidia-cuda-cccl==13.0.85
      nvidia-cuda-nvrtc==13.0.88
    ) ;;
  *) echo "CUDA_TOOLKIT must be 13.5 or 13.0, not $CUDA_TOOLKIT" >&2; exit 2 ;;
esac
PACKAGES+=(
  nvidia-cublas==13.10.1.6      # libcublas, libcublasLt
  nvidia-curand==10.4.5.76      # libcurand
)

stamp="$CUDA_DIR/.complete"
# The stamp compares as a set (sorted): reordering the list must not rebuild a folder that a running
# build may be using.
want="$(printf '%s\n' "${PACKAGES[@]%%#*}" | tr -d ' ' | sort)"
if [[ -f "$stamp" && "$(sort "$stamp")" == "$want" && -x "$CUDA_DIR/bin/nvcc" ]]; then
  echo "$CUDA_DIR"
  exit 0
fi

mkdir -p "$WHEELS"
for spec in $want; do
  name="${spec%%==*}"; version="${spec##*==}"
  pattern="$(echo "$name" | tr - _)-${version}-*.whl"
  # shellcheck disable=SC2086  # $pattern is a glob on purpose
  if ! compgen -G "$WHEELS/$pattern" >/dev/null; then
    echo "downloading $spec" >&2
    $PIP download --no-deps --only-binary=:all: --platform manylinux_2_27_x86_64 \
      --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 \
      --python-version 3.11 -d "$WHEELS" "$spec" >&2
  fi
done

echo "unpacking into $CUDA_DIR" >&2
rm -rf "$CUDA_DIR.tmp"
mkdir -p "$CUDA_DIR.tmp"
for spec in $want; do
  name="${spec%%==*}"; version="${spec##*==}"
  for whl in "$WHEELS"/"$(echo "$name" | tr - _)-${version}-"*.whl; do
    python3 -m zipfile -e "$whl" "$CUDA_DIR.tmp/unz" >&2
  done
done
# All CUDA 13 wheels share the prefix nvidia/cu13/{bin,include,lib,nvvm}: nvcc.profile's layout.
mv "$CUDA_DIR.tmp/unz/nvidia/cu13" "$CUDA_DIR.tmp/cuda"
rm -rf "$CUDA_DIR.tmp/unz"
T="$CUDA_DIR.tmp/cuda"
chmod +x "$T"/bin/* "$T"/nvvm/bin/* 2>/dev/null || true

ln -sfn lib "$T/lib64"
# Unversioned names for the linker (-lcublas ...): link to the highest soname present.
(
  cd "$T/lib"
  for base in libcublas libcublasLt libcudart libnvrtc libcurand; do
    target="$(ls "$base".so.* 2>/dev/null | grep -E "^$base\.so\.[0-9]+$" | sort -V | tail -1 || true)"
    [[ -n "$target" ]] || { echo "missing $base.so.N in the wheels" >&2; exit 1; }
    ln -sfn "$target" "$base.so"
  done
)

# The libcuda.so.1 link stub: generated from cuda.h (+ cudarc's driver bindings when the crate
# source is in cargo's registry), compiled, never shipped.
mkdir -p "$T/lib/stubs"
cudarc_sys=()
for f in "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/cudarc-*/src/driver/sys/mod.rs; do
  [[ -f "$f" ]] && cudarc_sys+=("$f")
done
python3 "$ROOT/scripts/cuda-stub-gen.py" "$T/include/cuda.h" "${cudarc_sys[@]}" \
  > "$T/lib/stubs/libcuda_stub.c"
cc -shared -fPIC -O0 -Wl,-soname,libcuda.so.1 -o "$T/lib/stubs/libcuda.so.1" \
  "$T/lib/stubs/libcuda_stub.c"
ln -sfn libcuda.so.1 "$T/lib/stubs/libcuda.so"

"$T/bin/nvcc" --version >&2
rm -rf "$CUDA_DIR"
mv "$T" "$CUDA_DIR"
rm -rf "$CUDA_DIR.tmp"
echo "$want" > "$stamp"
echo "$CUDA_DIR"
