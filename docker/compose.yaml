# A small aobake fleet (SPEC section 10): two API nodes and two CPU worker nodes sharing one
# PostgreSQL queue and one S3 bucket (MinIO), plus a GPU worker under the `gpu` profile.
#
#   printf 'change-me\n' > docker/tokens.txt     # bearer tokens of the API, one per line
#   docker compose -f docker/compose.yaml up --build
#   docker compose -f docker/compose.yaml --profile gpu up --build   # with the GPU worker
#
# The API is on the host's loopback at 8081 and 8082 (put a TLS proxy in front for anything
# else). The passwords below are for a local try-out: change them (and keep them out of the
# file) for anything else. docker/README.md has more.

x-aobake: &aobake
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: aobake:latest
  restart: unless-stopped
  # The variables object_store's AmazonS3Builder::from_env reads: MinIO's endpoint (plain
  # HTTP on the compose network), its keys and a region (MinIO ignores it; S3 needs one).
  environment:
    AWS_ENDPOINT: http://minio:9000
    AWS_ACCESS_KEY_ID: aobake
    AWS_SECRET_ACCESS_KEY: aobake-secret
    AWS_REGION: us-east-1
    AWS_ALLOW_HTTP: "true"
  depends_on:
    postgres:
      condition: service_healthy
    bucket:
      condition: service_completed_successfully
  # Longer than --shutdown-grace (30 s by default), so running jobs can finish before the kill.
  stop_grace_period: 40s
  # Every node serves /readyz (worker nodes on loopback: /readyz and /metrics only). The image has
  # no curl: bash's /dev/tcp sends the request, and the status line must say 200.
  healthcheck:
    test:
      - CMD
      - bash
      - -c
      - >-
        exec 3<>/dev/tcp/127.0.0.1/8080
        && printf 'GET /readyz HTTP/1.0\r\nHost: localhost\r\n\r\n' >&3
        && head -n 1 <&3 | grep -q ' 200 '
    interval: 10s
    timeout: 5s
    retries: 3
    start_period: 30s

x-api: &api
  <<: *aobake
  command:
    - serve
    - --listen=0.0.0.0:8080
    - --queue=postgres://aobake:aobake@postgres/aobake
    - --store=s3://aobake/jobs
    - --workers=0
    - --auth-tokens=/run/secrets/aobake_tokens
    - --log-format=json
  secrets:
    - aobake_tokens

x-worker: &worker
  <<: *aobake
  command:
    - worker
    - --listen=127.0.0.1:8080
    - --queue=postgres://aobake:aobake@postgres/aobake
    - --store=s3://aobake/jobs

services:
  postgres:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: aobake
      POSTGRES_PASSWORD: aobake
      POSTGRES_DB: aobake
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "aobake", "-d", "aobake"]
      interval: 5s
      timeout: 5s
      retries: 10

  # MinIO's images left Docker Hub in 2025-26; the default is the last official release on
  # quay.io. MINIO_IMAGE names another (a mirror, or your own build). The server image
  # carries `mc`, used by its health check and by `bucket` below.
  minio:
    image: ${MINIO_IMAGE:-quay.io/minio/minio:RELEASE.2025-09-07T16-13-09Z}
    restart: unless-stopped
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: aobake
      MINIO_ROOT_PASSWORD: aobake-secret
    volumes:
      - minio-data:/data
    # The console on the host's loopback only.
    ports:
      - "127.0.0.1:9001:9001"
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 10

  # One-shot: creates the bucket (again on every `up`: --ignore-existing), then exits.
  bucket:
    image: ${MINIO_IMAGE:-quay.io/minio/minio:RELEASE.2025-09-07T16-13-09Z}
    depends_on:
      minio:
        condition: service_healthy
    environment:
      MC_HOST_aobake: http://aobake:aobake-secret@minio:9000
    entrypoint: ["mc", "mb", "--ignore-existing", "aobake/aobake"]
    restart: "no"

  api-1:
    <<: *api
    ports:
      - "127.0.0.1:8081:8080"

  api-2:
    <<: *api
    ports:
      - "127.0.0.1:8082:8080"

  worker-1: *worker

  worker-2: *worker

  # Needs the NVIDIA Container Toolkit on the host; its driver's Vulkan ICD comes in through
  # the image's NVIDIA_DRIVER_CAPABILITIES (graphics).
  gpu-worker:
    <<: *aobake
    profiles: [gpu]
    command:
      - worker
      - --listen=127.0.0.1:8080
      - --queue=postgres://aobake:aobake@postgres/aobake
      - --store=s3://aobake/jobs
      - --gpu-workers=all
      - --workers=0
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

secrets:
  aobake_tokens:
    file: ./tokens.txt

volumes:
  postgres-data:
  minio-data:
