# Bearer tokens: one `NAME ROLE SHA256-DIGEST` line per token, made by
# `bridge-ope token --name NAME --role ROLE` (it prints the token for the client and this line;
# the file holds only digests). Replace the example line, whose token nobody holds.
# The TLS pair is a standard kubernetes.io/tls Secret named bridge-ope-tls, e.g. from cert-manager
# or `kubectl create secret tls bridge-ope-tls --cert=server.pem --key=server.key`; the server
# presents a renewed certificate without a restart (README, "Transport security").
apiVersion: v1
kind: Secret
metadata:
  name: bridge-ope-tokens
  labels:
    app.kubernetes.io/name: bridge-ope
type: Opaque
stringData:
  tokens: |
    example-admin admin 0000000000000000000000000000000000000000000000000000000000000000
