# docker compose -f docker/compose.yaml up --build
# Needs docker/tokens.txt (one bearer token per line, readable by the container's user 10001;
# edit it and `docker compose kill -s SIGHUP aobake` to reload).
services:
  aobake:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: aobake:latest
    command:
      - serve
      - --listen=0.0.0.0:8080
      - --log-format=json
      - --auth-tokens=/run/secrets/aobake_tokens
      - --shutdown-grace=30
    # Published on the host's loopback only; put a TLS proxy in front for anything else.
    ports:
      - "127.0.0.1:8080:8080"
    secrets:
      - aobake_tokens
    # Longer than --shutdown-grace, so running jobs can finish before the kill.
    stop_grace_period: 40s
    restart: unless-stopped
    # NVIDIA GPU (host with the NVIDIA Container Toolkit): uncomment.
    # deploy:
    #   resources:
    #     reservations:
    #       devices:
    #         - driver: nvidia
    #           count: all
    #           capabilities: [gpu, compute, graphics]
secrets:
  aobake_tokens:
    file: ./tokens.txt
