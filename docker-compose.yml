# TubeWatch, distributed: PostgreSQL, Redis, a prestart migration, the API, the workers, the
# 3D viewer and Prometheus, the API and workers sharing one data volume for scans and artefacts.
#
#   POSTGRES_PASSWORD=... docker compose up --build --scale worker=2
#   dashboard http://localhost:8000/ (TUBEWATCH_PUBLIC_URL), viewer http://localhost:8080
#   (TUBEWATCH_VIEWER_URL: where the viewer links handed to browsers point), Prometheus
#   http://localhost:9090 (scraping the API's and the workers' /metrics, deploy/prometheus.yml)
#   docker compose exec api python -m backend.cli token create --role admin
#
# There is no default password: compose refuses to start without POSTGRES_PASSWORD, and the
# service refuses example passwords outside development (TUBEWATCH_ENVIRONMENT).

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
  postgres-data:
  redis-data:
  prometheus-data:
