# The distributed mode (docs/FARM.md): one API, N bake workers, Redis (the Celery broker) and
# PostgreSQL (jobs, scenes, owners), scenes and bake outputs on one volume every service mounts.
#
#   docker compose up -d --scale worker=4
#
# NVIDIA GPUs for the workers: install the NVIDIA container toolkit and uncomment `deploy:` below;
# EGL then loads the NVIDIA vendor library (/usr/share/glvnd/egl_vendor.d/10_nvidia.json, mounted by
# the toolkit with NVIDIA_DRIVER_CAPABILITIES=graphics) and the same code runs on the GPU.
x-probebake-env: &probebake-env
  PROBEBAKE_DATABASE_URL: postgresql+psycopg://probebake:probebake@postgres:5432/probebake
  PROBEBAKE_BROKER_URL: redis://redis:6379/0
  PROBEBAKE_STORAGE_DIR: /shared
  PROBEBAKE_WORKERS: "0"
  # the longest bake you expect, with room: a task unacknowledged for longer is delivered again
  PROBEBAKE_VISIBILITY_TIMEOUT_S: "21600"

services:
  api:
    build: .
    image: probebake:latest
    command: ["probebake", "serve", "--host", "0.0.0.0", "--port", "8000", "--data", "/data"]
    environment:
      <<: *probebake-env
      PROBEBAKE_API_KEYS: ${PROBEBAKE_API_KEYS:-}
    ports: ["8000:8000"]
    volumes: ["shared:/shared", "api-data:/data"]
    depends_on:
      postgres: {condition: service_healthy}
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 15s
      timeout: 5s
      retries: 3
    restart: unless-stopped

  worker:
    image: probebake:latest
    command: ["probebake", "worker", "--data", "/data"]
    environment:
      <<: *probebake-env
      NVIDIA_DRIVER_CAPABILITIES: graphics,compute,utility
    volumes: ["shared:/shared"]
    depends_on:
      api: {condition: service_started}
      postgres: {condition: service_healthy}
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "probebake", "worker", "--check"]
      interval: 15s
      timeout: 10s
      retries: 3
    stop_grace_period: 60s   # SIGTERM: the running bake is given back to the queue at its next batch
    restart: unless-stopped
    # deploy:
    #   resources:
    #     reservations:
    #       devices: [{driver: nvidia, count: 1, capabilities: [gpu, graphics]}]

  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes"]
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

  postgres:
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: probebake
      POSTGRES_PASSWORD: probebake
      POSTGRES_DB: probebake
    volumes: ["postgres-data:/var/lib/postgresql/data"]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U probebake -d probebake"]
      interval: 5s
      timeout: 3s
      retries: 10

volumes:
  shared: {}
  api-data: {}
  redis-data: {}
  postgres-data: {}
