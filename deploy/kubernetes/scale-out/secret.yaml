# The Postgres database the server and every worker share: an existing, empty database whose
# user may create tables (the service applies its migrations at start). Replace the example URL.
# `?sslmode=require` (or verify-full with a CA) when the server is reached over a network.
apiVersion: v1
kind: Secret
metadata:
  name: bridge-ope-database
  labels:
    app.kubernetes.io/name: bridge-ope
type: Opaque
stringData:
  OPE_DATABASE: postgres://bridge_ope:change-me@postgres.example.internal:5432/bridge_ope?sslmode=require
