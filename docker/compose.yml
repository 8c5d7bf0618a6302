# meshtex on one host: `docker compose -f docker/compose.yml up` (from the repository root) gives the
# API on port 8000 with Redis, MinIO, one preparation worker (CPU: load, validate, UVs) and one GPU
# worker (the model and the bake). Secrets come from docker/.env (see docker/README.md):
# MINIO_ROOT_PASSWORD and MESHTEX_API_KEYS at least. More preparation workers (cheap CPU hosts):
# `docker compose up --scale prep=4`.
name: meshtex

x-meshtex-env: &meshtex-env
  MESHTEX_REDIS_URL: redis://redis:6379/0
  MESHTEX_STORAGE_URL: s3://meshtex/jobs
  AWS_ENDPOINT_URL: http://minio:9000
  AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-meshtex}
  AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD in docker/.env}
  AWS_REGION: us-east-1
  # texture jobs prepare on this queue (the `prep` service) and go on to the GPU queue (`worker`)
  MESHTEX_PREP_QUEUE_NAME: meshtex-prep

services:
  redis:
    image: redis:7.4-alpine
    # noeviction: a full Redis refuses writes (the API answers 503) instead of evicting job records
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--save", "",
              "--maxmemory-policy", "noeviction"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  minio:
    image: minio/minio:RELEASE.2025-04-22T22-12-26Z
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-meshtex}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD in docker/.env}
    volumes:
      - minio-data:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  # creates the bucket once MinIO answers, then exits
  minio-init:
    image: minio/mc:RELEASE.2025-04-16T18-13-26Z
    depends_on:
      minio:
        condition: service_healthy
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-meshtex}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD in docker/.env}
    entrypoint:
      - /bin/sh
      - -c
      # the bucket, and unfinished multipart uploads (a process killed mid-upload) aborted after a day
      - >-
        mc alias set local http://minio:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD" &&
        mc mb --ignore-existing local/meshtex &&
        mc admin config set local api stale_uploads_expiry=24h stale_uploads_cleanup_interval=6h
    restart: "no"

  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: meshtex:cpu
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    env_file:
      - path: .env
        required: false
    environment:
      <<: *meshtex-env
    ports:
      - "8000:8000"
    depends_on:
      redis:
        condition: service_healthy
      minio-init:
        condition: service_completed_successfully
    restart: unless-stopped

  worker:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        TORCH_INDEX: https://pypi.org/simple
    image: meshtex:cuda
    command: ["worker", "--queues", "gpu", "--device", "cuda:0"]
    env_file:
      - path: .env
        required: false
    environment:
      <<: *meshtex-env
      MESHTEX_MODEL_PATH: ${MESHTEX_MODEL_PATH:-}
      HF_HOME: /home/meshtex/.cache/huggingface
    volumes:
      - ${HF_CACHE:-~/.cache/huggingface}:/home/meshtex/.cache/huggingface:ro
    healthcheck:
      disable: true
    depends_on:
      redis:
        condition: service_healthy
      minio-init:
        condition: service_completed_successfully
    # SIGTERM drains: the running job finishes (or is requeued after MESHTEX_SHUTDOWN_GRACE_S)
    stop_grace_period: 90s
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["0"]
              capabilities: [gpu, compute, utility, graphics]
    restart: unless-stopped

  # preparation: no GPU, no model; it unwraps the next jobs while the GPU runs the current one
  prep:
    image: meshtex:cpu
    command: ["worker", "--queues", "prep", "--device", "cpu"]
    env_file:
      - path: .env
        required: false
    environment:
      <<: *meshtex-env
    healthcheck:
      disable: true
    depends_on:
      redis:
        condition: service_healthy
      minio-init:
        condition: service_completed_successfully
    stop_grace_period: 90s
    restart: unless-stopped

  # a worker for machines without a GPU (the tiny model): docker compose --profile cpu up
  worker-cpu:
    profiles: ["cpu"]
    image: meshtex:cpu
    command: ["worker", "--queues", "gpu,prep", "--device", "cpu"]
    env_file:
      - path: .env
        required: false
    environment:
      <<: *meshtex-env
    healthcheck:
      disable: true
    depends_on:
      redis:
        condition: service_healthy
      minio-init:
        condition: service_completed_successfully
    stop_grace_period: 90s
    restart: unless-stopped

volumes:
  redis-data:
  minio-data:
