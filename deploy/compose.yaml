# The service and a Prometheus that scrapes it, on one machine:
#   docker compose -f deploy/compose.yaml up --build
# Both publish on the host's loopback only: the service runs without tokens or TLS here (add
# OPE_AUTH_TOKENS, OPE_TLS_CERT and OPE_TLS_KEY before publishing it further; see
# deploy/bridge-ope.env).
services:
  bridge-ope:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: bridge-ope:latest
    command: ["serve"]
    environment:
      OPE_LISTEN: "0.0.0.0:50051"
      OPE_DATABASE: /data/bridge-ope.db
      OPE_METRICS_ADDR: "0.0.0.0:9464"
      OPE_LOG_JSON: "true"
    ports:
      - "127.0.0.1:50051:50051"
    volumes:
      - bridge-ope-data:/data
    restart: unless-stopped
  prometheus:
    image: prom/prometheus:v2.53.0
    command: ["--config.file=/etc/prometheus/prometheus.yml"]
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - bridge-ope
volumes:
  bridge-ope-data: {}
