# syntax=docker/dockerfile:1
# aobake: the HTTP service (`aobake serve`) and the worker nodes (`aobake worker`), one image.
# Build from the repository root:
#   docker build -f docker/Dockerfile -t aobake .
# (BuildKit reads docker/Dockerfile.dockerignore for this Dockerfile.)

# --- build: the release binary ---
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src src
# Compiled into the binary: the WGSL kernels, the report font (src/bench) and the job store's
# SQL migrations (sqlx::migrate!).
COPY shaders shaders
COPY assets/fonts assets/fonts
COPY migrations migrations
# The viewer page (src/service/viewer.rs embeds both; the bundle is committed, no Node needed).
COPY viewer/index.html viewer/index.html
COPY viewer/dist viewer/dist
# The registry and the target folder are BuildKit caches: a rebuild after a source change
# recompiles aobake, not its dependencies. The binary is copied out of the cached target.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked \
 && cp target/release/aobake /usr/local/bin/aobake

# --- runtime: slim Debian with CA certificates (S3 and other TLS endpoints), the Vulkan loader
# and Mesa (lavapipe, software Vulkan), so the wgpu path runs on CPUs when the host has no GPU ---
FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates libvulkan1 mesa-vulkan-drivers \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /nonexistent --shell /usr/sbin/nologin aobake \
 && mkdir -p /var/lib/aobake \
 && chown aobake: /var/lib/aobake
COPY --from=build /usr/local/bin/aobake /usr/local/bin/aobake
# Mesa wants a private runtime dir; without one it only warns.
ENV XDG_RUNTIME_DIR=/tmp
# NVIDIA GPUs: run with the NVIDIA Container Toolkit (`docker run --gpus all` or compose's
# device reservation) and NVIDIA_DRIVER_CAPABILITIES including `graphics`, which mounts the
# driver's Vulkan ICD into the container; the Vulkan loader installed here then finds it.
ENV NVIDIA_DRIVER_CAPABILITIES=compute,graphics,utility
USER aobake
# A folder the service's user may write: for the embedded store of a lone `aobake serve`
# (`--data-dir /var/lib/aobake`, with a volume there to keep it across containers).
WORKDIR /var/lib/aobake
EXPOSE 8080
STOPSIGNAL SIGTERM
ENTRYPOINT ["aobake"]
# 0.0.0.0 inside the container; publish the port on the host's loopback, or give
# --auth-tokens (see compose.yaml): without tokens the API is unauthenticated.
CMD ["serve", "--listen", "0.0.0.0:8080", "--log-format", "json"]
