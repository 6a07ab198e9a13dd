# The image deploy/k8s/deployment.yaml runs: echovla built with CUDA 13 on NVIDIA's devel image, run
# on NVIDIA's runtime image (cuBLAS, cuRAND, NVRTC, cudart are in it; the driver's libcuda.so.1 comes
# from the host through the NVIDIA container toolkit). The CPU image is the repository root's
# Dockerfile. Build from the root:
#
#   docker build -f deploy/docker/Dockerfile -t echovla:0.1.0-cuda .
#   docker run --gpus all -p 8080:8080 -v /path/to/Qwen2.5-Omni-3B:/models/model:ro echovla:0.1.0-cuda
#
# CUDA_COMPUTE_CAP 80 (default): candle's kernels as compute_80 PTX, which the driver JIT-compiles
# for 8.0 (A100), 8.6 (RTX 3090) and 9.0 (H100/H200) alike; "90" would give arch-specific
# compute_90a PTX that runs on 9.0 only (docs/cuda.md). The host needs an R580+ driver (CUDA 13).
# Not built on the development machine (no Docker, no base images there); linted by
# scripts/lint-docker.sh (hadolint) and tests/dockerfiles.rs.

ARG CUDA_VERSION=13.0.0
ARG BASE_OS=ubuntu24.04

FROM nvidia/cuda:${CUDA_VERSION}-devel-${BASE_OS} AS build
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential ca-certificates curl pkg-config \
    && rm -rf /var/lib/apt/lists/*
# The toolchain of the root Dockerfile's rust:1.95 image.
RUN curl --proto '=https' --tlsv1.2 -sSf https://sh.rustup.rs \
    | sh -s -- -y --profile minimal --default-toolchain 1.95
ENV PATH=/root/.cargo/bin:$PATH
ARG CUDA_COMPUTE_CAP=80
ENV CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP \
    CUDA_HOME=/usr/local/cuda
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY models ./models
COPY benches ./benches
COPY proto ./proto
RUN cargo build --release --features cuda --bin echovla

FROM nvidia/cuda:${CUDA_VERSION}-runtime-${BASE_OS}
# curl for the HEALTHCHECK only.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates curl fonts-dejavu-core \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --uid 10001 --user-group --no-create-home --shell /usr/sbin/nologin echovla
COPY --from=build /src/target/release/echovla /usr/local/bin/echovla
# The uid deployment.yaml runs as; the process writes nothing but logs to stderr.
USER 10001:10001
ENV NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility
# The checkpoint (Hugging Face layout), mounted read-only: /models/model by default.
VOLUME ["/models"]
EXPOSE 8080
# /health answers as soon as the server listens; a 3B checkpoint may load for minutes before that.
HEALTHCHECK --interval=30s --timeout=5s --start-period=600s --retries=3 \
    CMD ["curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/health"]
ENTRYPOINT ["/usr/local/bin/echovla"]
CMD ["serve", "--model", "/models/model", "--device", "cuda", "--host", "0.0.0.0", "--port", "8080"]
