# TubeWatch, distributed: PostgreSQL, Redis, MinIO (the object store of scans, bags and
# artefacts), a prestart migration, the API, the workers, the 3D viewer and Prometheus. The
# data volume is each process's local spool only: temp files, mover-run journals, a read cache.
#
#   POSTGRES_PASSWORD=... MINIO_ROOT_PASSWORD=... docker compose up --build --scale worker=2
#   dashboard http://localhost:8000/ (TUBEWATCH_PUBLIC_URL), viewer http://localhost:8080
#   (TUBEWATCH_VIEWER_URL: where the viewer links handed to browsers point), Prometheus
#   http://localhost:9090 (scraping the API's and the workers' /metrics, deploy/prometheus.yml)
#   docker compose exec api python -m backend.cli token create --role admin
#
# There is no default password: compose refuses to start without POSTGRES_PASSWORD and
# MINIO_ROOT_PASSWORD, and the service refuses example passwords outside development
# (TUBEWATCH_ENVIRONMENT). The API and workers use MinIO's root user here; give them a user of
# their own, limited to the bucket, where more than TubeWatch uses the store.

name: tubewatch

x-service-env: &service-env
  TUBEWATCH_ENVIRONMENT: ${TUBEWATCH_ENVIRONMENT:-production}
  DATABASE_URL: postgresql+psycopg://tubewatch:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/tubewatch
  REDIS_URL: redis://redis:6379/0
  TUBEWATCH_DATA_DIR: /data
  TUBEWATCH_MAX_UPLOAD_BYTES: ${TUBEWATCH_MAX_UPLOAD_BYTES:-536870912}
  TUBEWATCH_PUBLIC_URL: ${TUBEWATCH_PUBLIC_URL:-http://localhost:8000}
  TUBEWATCH_VIEWER_URL: ${TUBEWATCH_VIEWER_URL:-http://localhost:8080}
  TUBEWATCH_LOG_FORMAT: ${TUBEWATCH_LOG_FORMAT:-json}
  TUBEWATCH_STORAGE: s3
  TUBEWATCH_S3_BUCKET: ${TUBEWATCH_S3_BUCKET:-tubewatch}
  TUBEWATCH_S3_ENDPOINT_URL: http://minio:9000
  TUBEWATCH_S3_REGION: us-east-1
  AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-tubewatch}
  AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD}

x-app: &app
  build:
    context: .
    dockerfile: Dockerfile
  image: tubewatch:latest
  environment: *service-env
  volumes:
    - tubewatch-data:/data
  restart: unless-stopped

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: tubewatch
      POSTGRES_DB: tubewatch
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U tubewatch -d tubewatch"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  minio:
    image: minio/minio:RELEASE.2025-04-22T22-12-26Z
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-tubewatch}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD}
    volumes:
      - minio-data:/data
    ports:
      - "${TUBEWATCH_MINIO_CONSOLE_PORT:-9001}:9001"
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  minio-init:
    # The bucket, made once (the API refuses to start on a bucket that does not exist).
    image: minio/minio:RELEASE.2025-04-22T22-12-26Z
    entrypoint: ["/bin/sh", "-c"]
    command: ["mc alias set store http://minio:9000 \"$$MINIO_ROOT_USER\" \"$$MINIO_ROOT_PASSWORD\" && mc mb --ignore-existing \"store/$$BUCKET\""]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-tubewatch}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD}
      BUCKET: ${TUBEWATCH_S3_BUCKET:-tubewatch}
    restart: "no"
    depends_on:
      minio:
        condition: service_healthy

  prestart:
    <<: *app
    command: ["python", "-m", "backend.prestart"]
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy

  api:
    <<: *app
    command: ["python", "-m", "backend.cli", "serve", "--host", "0.0.0.0", "--port", "8000",
              "--workers", "0", "--no-viewer", "--no-migrate"]
    ports:
      - "${TUBEWATCH_PORT:-8000}:8000"
    depends_on:
      prestart:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
      minio-init:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-c",
             "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health/ready', timeout=4).status != 200)"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s

  viewer:
    <<: *app
    # Reads comparisons from the API over HTTP only (no database, no data volume); the
    # dashboard at TUBEWATCH_PUBLIC_URL may frame it.
    command: ["python", "-m", "frontend.viewer", "--api", "http://api:8000", "--host", "0.0.0.0",
              "--port", "8080"]
    environment:
      TUBEWATCH_PUBLIC_URL: ${TUBEWATCH_PUBLIC_URL:-http://localhost:8000}
    volumes: []
    ports:
      - "${TUBEWATCH_VIEWER_PORT:-8080}:8080"
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c",
             "import socket; socket.create_connection(('127.0.0.1', 8080), timeout=4).close()"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s

  worker:
    <<: *app
    command: ["python", "-m", "worker", "--concurrency", "1", "--hostname", "worker@%h"]
    environment:
      <<: *service-env
      # Its tasks' counts and durations for Prometheus (deploy/prometheus.yml), inside the
      # compose network only (no published port).
      TUBEWATCH_WORKER_METRICS_PORT: "9808"
      TUBEWATCH_WORKER_METRICS_HOST: 0.0.0.0
    depends_on:
      prestart:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
      minio-init:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD-SHELL", "python -m celery -A worker.app inspect ping --timeout 5 -d worker@$$HOSTNAME"]
      interval: 30s
      timeout: 15s
      retries: 3
      start_period: 30s

  prometheus:
    image: prom/prometheus:v2.53.2
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus",
              "--storage.tsdb.retention.time=30d"]
    volumes:
      - ./deploy/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "${TUBEWATCH_PROMETHEUS_PORT:-9090}:9090"
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 10s
      timeout: 5s
      retries: 6
    restart: unless-stopped

volumes:
  tubewatch-data:
  minio-data:
  postgres-data:
  redis-data:
  prometheus-data:
