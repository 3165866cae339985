# syntax=docker/dockerfile:1.7
# CPU image of the IMLE-VLA policy server. Build from the repository root:
#   docker build -f deploy/Dockerfile -t imle-vla:cpu .
# (or `docker compose up` from deploy/, which does the same).

ARG RUST_VERSION=1
ARG DEBIAN_RELEASE=bookworm

# ---- build ----------------------------------------------------------------------------------
FROM rust:${RUST_VERSION}-slim-${DEBIAN_RELEASE} AS build
WORKDIR /src
# protoc comes vendored through build.rs (protoc-bin-vendored), so no protobuf-compiler here.
COPY . .
# Cache mounts keep the registry and the target dir between builds; the binary is copied out of
# the cached target dir in the same step, since cache mounts are not part of the image.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked --bin imle-vla \
 && install -D -m 0755 target/release/imle-vla /out/imle-vla

# ---- runtime --------------------------------------------------------------------------------
FROM debian:${DEBIAN_RELEASE}-slim AS runtime
# curl is for the HEALTHCHECK only; ca-certificates for any outbound TLS the operator configures.
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates curl \
 && rm -rf /var/lib/apt/lists/*
COPY --from=build /out/imle-vla /usr/local/bin/imle-vla
COPY deploy/docker-entrypoint.sh /usr/local/bin/docker-entrypoint.sh
# The built-in default model (the trained miniature), written by the binary itself, so the image serves out of the box.
# Mount a real checkpoint under /checkpoints and point IMLE_VLA_CHECKPOINT at it to replace it.
RUN imle-vla export-default /models/default \
 && chmod -R a+rX /models \
 && useradd --system --uid 10001 --user-group --home-dir /nonexistent --shell /usr/sbin/nologin imle \
 && install -d -o imle -g imle /checkpoints
USER 10001:10001

ENV IMLE_VLA_CHECKPOINT=/models/default \
    IMLE_VLA_HOST=0.0.0.0 \
    IMLE_VLA_GRPC_PORT=50051 \
    IMLE_VLA_HTTP_PORT=8080 \
    IMLE_VLA_WS_PORT=8000 \
    RUST_LOG=info
# gRPC, HTTP (health, metrics, JSON API), openpi websocket.
EXPOSE 50051 8080 8000
VOLUME ["/checkpoints"]

# Ready means loaded, warmed and not draining; the start period covers loading a large checkpoint.
HEALTHCHECK --interval=10s --timeout=3s --start-period=120s --retries=3 \
  CMD ["/bin/sh", "-c", "curl -fsS -o /dev/null http://127.0.0.1:${IMLE_VLA_HTTP_PORT}/readyz || exit 1"]

ENTRYPOINT ["/usr/local/bin/docker-entrypoint.sh"]
CMD ["serve"]
