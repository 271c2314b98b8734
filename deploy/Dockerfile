# Multi-stage build of the bridge-ope binary. Build from the repository root:
#   docker build -f deploy/Dockerfile -t bridge-ope .
# Run (the database lives in the /data volume):
#   docker run -p 127.0.0.1:50051:50051 -v bridge-ope-data:/data bridge-ope
# The service listens on all interfaces of the container (OPE_LISTEN below) so that the port can
# be published; without tokens it is open to whoever reaches that port, so publish it on the
# host's loopback as above, or configure authentication and TLS (README, "Authentication" and
# "Transport security") first:
#   docker run -p 50051:50051 -v bridge-ope-data:/data -v /etc/bridge-ope:/etc/bridge-ope:ro \
#     -e OPE_AUTH_TOKENS=/etc/bridge-ope/tokens \
#     -e OPE_TLS_CERT=/etc/bridge-ope/tls/server.pem -e OPE_TLS_KEY=/etc/bridge-ope/tls/server.key \
#     bridge-ope
# (add -e OPE_TLS_CLIENT_CA=/etc/bridge-ope/tls/client-ca.pem to require client certificates).
# Prometheus metrics (README, "Metrics"; no authentication, so publish on loopback only):
#   docker run ... -e OPE_METRICS_ADDR=0.0.0.0:9464 -p 127.0.0.1:9464:9464 bridge-ope
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
# protoc comes from the protoc-bin-vendored crate; nothing else is needed to build.
RUN cargo build --release --locked -p bridge-ope && strip target/release/bridge-ope

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin bridge-ope \
    && mkdir -p /data && chown bridge-ope /data
COPY --from=build /src/target/release/bridge-ope /usr/local/bin/bridge-ope
USER bridge-ope
WORKDIR /data
ENV OPE_LISTEN=0.0.0.0:50051 \
    OPE_DATABASE=/data/bridge-ope.db \
    OPE_LOG_JSON=true
EXPOSE 50051
VOLUME ["/data"]
ENTRYPOINT ["/usr/local/bin/bridge-ope"]
CMD ["serve"]
