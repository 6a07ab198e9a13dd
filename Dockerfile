# CPU image of the echovla server. The CUDA image is deploy/docker/Dockerfile (docs/cuda.md).
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY models ./models
COPY benches ./benches
COPY proto ./proto
RUN cargo build --release --bin echovla

FROM debian:bookworm-slim
# curl for the HEALTHCHECK only.
# hadolint ignore=DL3008
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates curl fonts-dejavu-core \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --uid 10001 --user-group --no-create-home --shell /usr/sbin/nologin echovla
COPY --from=build /src/target/release/echovla /usr/local/bin/echovla
COPY models /opt/echovla/models
USER 10001:10001
# Mount a checkpoint at /model and add `--model /model`; without it the bundled EchoVLA-mini
# (/opt/echovla/models/echovla-mini, synthetic-world only) answers; `--model demo` is the random one.
VOLUME ["/model"]
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=120s --retries=3 \
    CMD ["curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/health"]
ENTRYPOINT ["echovla", "serve", "--host", "0.0.0.0", "--port", "8080"]
