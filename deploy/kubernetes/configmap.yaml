# The service's flags as environment variables (every one is a `bridge-ope serve` flag; see
# deploy/bridge-ope.env for what each does).
apiVersion: v1
kind: ConfigMap
metadata:
  name: bridge-ope
  labels:
    app.kubernetes.io/name: bridge-ope
data:
  OPE_LISTEN: "0.0.0.0:50051"
  OPE_DATABASE: /data/bridge-ope.db
  OPE_METRICS_ADDR: "0.0.0.0:9464"
  OPE_AUTH_TOKENS: /etc/bridge-ope/tokens/tokens
  OPE_TLS_CERT: /etc/bridge-ope/tls/tls.crt
  OPE_TLS_KEY: /etc/bridge-ope/tls/tls.key
  OPE_LOG: info
  OPE_LOG_JSON: "true"
  OPE_MAX_CONCURRENT_EVALUATIONS: "2"
  OPE_MAX_QUEUED_EVALUATIONS: "16"
  OPE_SAMPLER_THREADS: "2"
