# CPU image of the echovla server. For CUDA, build on an nvidia/cuda *-devel image with
# `cargo build --release --features cuda` and run with `--device cuda`.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY models ./models
COPY benches ./benches
COPY proto ./proto
RUN cargo build --release --bin echovla

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates fonts-dejavu-core \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/echovla /usr/local/bin/echovla
COPY models /opt/echovla/models
EXPOSE 8080
# Mount a checkpoint at /model and add `--model /model`; without it the built-in demo model
# (random weights) answers.
ENTRYPOINT ["echovla", "serve", "--host", "0.0.0.0", "--port", "8080"]
