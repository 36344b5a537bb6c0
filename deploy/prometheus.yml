# Prometheus for docker-compose.yml: scrapes the API's /metrics (requests and latencies by
# route, comparisons by status, their stage durations and the queue, read from the database,
# so one API process reports what every worker did). No token: keep the port on the plant
# network.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: tubewatch-api
    metrics_path: /metrics
    static_configs:
      - targets: ["api:8000"]
