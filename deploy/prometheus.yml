# Prometheus for docker-compose.yml: scrapes the API's /metrics (requests and latencies by
# route, the mover streams it holds; comparisons by status, their stage durations, the queue
# and the webhook deliveries, read from the database, so one API process reports what every
# worker did) and each worker's (its tasks by name and outcome and their durations, on
# TUBEWATCH_WORKER_METRICS_PORT). No token: keep the ports on the plant network.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: tubewatch-api
    metrics_path: /metrics
    static_configs:
      - targets: ["api:8000"]

  # Every replica of the worker service (docker compose up --scale worker=N): compose's DNS
  # answers the service name with each container's address.
  - job_name: tubewatch-worker
    metrics_path: /metrics
    dns_sd_configs:
      - names: ["worker"]
        type: A
        port: 9808
