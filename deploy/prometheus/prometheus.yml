# Prometheus for deploy/compose.yaml: scrapes every lipstream replica on its service
# port (8765, the same port as the WebSockets; /metrics is plain HTTP on it).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: lipstream
    metrics_path: /metrics
    # Docker's DNS answers one A record per replica of the compose service, so
    # `docker compose up --scale lipstream=N` needs no change here.
    dns_sd_configs:
      - names: ["lipstream"]
        type: A
        port: 8765
        refresh_interval: 15s

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
