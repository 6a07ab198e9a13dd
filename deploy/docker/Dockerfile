# The image deploy/k8s/deployment.yaml runs: echovla built with CUDA, on NVIDIA's CUDA runtime (the
# CUDA counterpart of the CPU image in the repository root's Dockerfile). Build from the root:
#
#   docker build -f deploy/docker/Dockerfile --build-arg CUDA_COMPUTE_CAP=90 -t echovla:0.1.0-cuda .
#
# CUDA_COMPUTE_CAP: the cards the kernels are compiled for (86: RTX 3090, 80: A100, 90: H100).
# Not built on the development machine (no Docker, no GPU there): see docs/deploy.md.

FROM nvidia/cuda:12.6.3-devel-ubuntu24.04 AS build
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential ca-certificates curl pkg-config \
    && rm -rf /var/lib/apt/lists/*
# The toolchain of the root Dockerfile's rust:1.95 image.
RUN curl --proto '=https' --tlsv1.2 -sSf https://sh.rustup.rs | sh -s -- -y --profile minimal --default-toolchain 1.95
ENV PATH=/root/.cargo/bin:$PATH
ARG CUDA_COMPUTE_CAP=90
ENV CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY models ./models
COPY benches ./benches
COPY proto ./proto
RUN cargo build --release --features cuda --bin echovla

FROM nvidia/cuda:12.6.3-runtime-ubuntu24.04
COPY --from=build /src/target/release/echovla /usr/local/bin/echovla
# The uid deployment.yaml runs as; the process writes nothing but logs to stderr.
USER 10001:10001
EXPOSE 8080
ENTRYPOINT ["/usr/local/bin/echovla"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8080"]
