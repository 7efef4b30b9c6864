# aobake HTTP service. Build from the repository root:
#   docker build -f docker/Dockerfile -t aobake .
# (BuildKit reads docker/Dockerfile.dockerignore for this Dockerfile.)

# --- build: the release binary ---
FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src src
COPY shaders shaders
RUN cargo build --release --locked --bin aobake

# --- runtime: slim Debian with the Vulkan loader and Mesa (lavapipe, software Vulkan), so the
# wgpu path runs on CPUs when the host has no GPU ---
FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends libvulkan1 mesa-vulkan-drivers \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /nonexistent --shell /usr/sbin/nologin aobake
COPY --from=build /src/target/release/aobake /usr/local/bin/aobake
# Mesa wants a private runtime dir; without one it only warns.
ENV XDG_RUNTIME_DIR=/tmp
# NVIDIA GPUs: run with the NVIDIA Container Toolkit (`docker run --gpus all` or compose's
# device reservation) and NVIDIA_DRIVER_CAPABILITIES including `graphics`, which mounts the
# driver's Vulkan ICD into the container; the Vulkan loader installed here then finds it.
ENV NVIDIA_DRIVER_CAPABILITIES=compute,graphics,utility
USER aobake
EXPOSE 8080
STOPSIGNAL SIGTERM
ENTRYPOINT ["aobake"]
# 0.0.0.0 inside the container; publish the port on the host's loopback, or give
# --auth-tokens (see compose.yaml): without tokens the API is unauthenticated.
CMD ["serve", "--listen", "0.0.0.0:8080", "--log-format", "json"]
