# Flags shared by the server and the workers of the scale-out deployment, as environment
# variables (each is a `bridge-ope serve` or `bridge-ope worker` flag; deploy/bridge-ope.env says
# what each does; a variable a subcommand does not have is ignored by it). The database URL,
# which holds a password, is in the bridge-ope-database Secret.
apiVersion: v1
kind: ConfigMap
metadata:
  name: bridge-ope-scale-out
  labels:
    app.kubernetes.io/name: bridge-ope
data:
  OPE_LISTEN: "0.0.0.0:50051"
  OPE_METRICS_ADDR: "0.0.0.0:9464"
  OPE_AUTH_TOKENS: /etc/bridge-ope/tokens/tokens
  OPE_TLS_CERT: /etc/bridge-ope/tls/tls.crt
  OPE_TLS_KEY: /etc/bridge-ope/tls/tls.key
  OPE_LOG: info
  OPE_LOG_JSON: "true"
  OPE_MAX_CONCURRENT_EVALUATIONS: "2"
  OPE_MAX_QUEUED_EVALUATIONS: "16"
  OPE_SAMPLER_THREADS: "2"
  OPE_LEASE_SECONDS: "30"
