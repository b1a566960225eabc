# lipstream with Redis (rooms across replicas), Prometheus and Grafana.
#
#   docker compose -f deploy/compose.yaml up --build
#
#   service     http://localhost:8765  (ws://localhost:8765/v1/publish, /metrics, /readyz)
#   prometheus  http://localhost:9090
#   grafana     http://localhost:3000  (dashboard "lipstream"; anonymous viewer, admin/admin)
#
# Scale out with `--scale lipstream=3` after removing the fixed host port below (or put a
# proxy in front); Prometheus finds every replica through Docker's DNS (see
# prometheus/prometheus.yml). Validated by tests/deploy/test_manifests.py.

name: lipstream

services:
  lipstream:
    build:
      context: ..
      dockerfile: Dockerfile
    image: lipstream:0.1.0
    environment:
      LIPSTREAM_BROKER_URL: redis://redis:6379/0
      LIPSTREAM_SERVER_DRAIN_TIMEOUT_S: "10"
      LIPSTREAM_SERVER_LOG_LEVEL: info
      LIPSTREAM_LIMITS_MAX_SESSIONS: "256"
    ports:
      - "8765:8765"
    depends_on:
      redis:
        condition: service_healthy
    # SIGTERM drains; compose waits this long before SIGKILL (default 10 s would cut
    # the drain short). Must exceed LIPSTREAM_SERVER_DRAIN_TIMEOUT_S.
    stop_signal: SIGTERM
    stop_grace_period: 30s
    restart: unless-stopped
    read_only: true
    tmpfs:
      - /tmp
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    # The image's HEALTHCHECK (lipstream healthcheck) applies; it is not repeated here.

  redis:
    image: redis:7-alpine
    # Pub/sub only: nothing to persist.
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    depends_on:
      - lipstream
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: admin
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/lipstream.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  prometheus-data:
  grafana-data:
