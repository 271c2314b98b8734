# The scale-out deployment on one host: a Postgres server, the gRPC server without an in-process
# worker, two training workers sharing the Postgres job queue, and a Prometheus scraping all three:
#   docker compose -f deploy/compose-scale-out.yaml up --build --scale worker=3
# Only the gRPC and Prometheus ports are published, on the host's loopback; the service runs
# without tokens or TLS here (see deploy/bridge-ope.env before publishing it further).
x-database: &database
  OPE_DATABASE: postgres://bridge_ope:bridge_ope@postgres:5432/bridge_ope
services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: bridge_ope
      POSTGRES_PASSWORD: bridge_ope
      POSTGRES_DB: bridge_ope
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "bridge_ope"]
      interval: 2s
      retries: 30
    restart: unless-stopped
  bridge-ope:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: bridge-ope:latest
    command: ["serve"]
    environment:
      <<: *database
      OPE_NO_WORKER: "true"
      OPE_LISTEN: "0.0.0.0:50051"
      OPE_METRICS_ADDR: "0.0.0.0:9464"
      OPE_LOG_JSON: "true"
    ports:
      - "127.0.0.1:50051:50051"
    depends_on:
      postgres:
        condition: service_healthy
    restart: unless-stopped
  worker:
    image: bridge-ope:latest
    command: ["worker"]
    environment:
      <<: *database
      OPE_METRICS_ADDR: "0.0.0.0:9464"
      OPE_LOG_JSON: "true"
    deploy:
      replicas: 2
    depends_on:
      bridge-ope:
        condition: service_started
    restart: unless-stopped
  prometheus:
    image: prom/prometheus:v2.53.0
    command: ["--config.file=/etc/prometheus/prometheus.yml"]
    volumes:
      - ./prometheus-scale-out.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - bridge-ope
volumes:
  postgres-data: {}
