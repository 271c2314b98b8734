# The gRPC server without an in-process worker (OPE_NO_WORKER): it accepts uploads, queues
# training jobs in Postgres and runs evaluations; the workers (worker.yaml) train. One replica,
# replaced with Recreate: a starting server marks the evaluations still stored as running as
# failed (their server died), so two servers on one database would fail each other's.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bridge-ope-server
  labels:
    app.kubernetes.io/name: bridge-ope
    app.kubernetes.io/component: server
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: bridge-ope
      app.kubernetes.io/component: server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bridge-ope
        app.kubernetes.io/component: server
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: server
          image: bridge-ope:latest  # built from deploy/Dockerfile
          args: ["serve"]
          env:
            - name: OPE_NO_WORKER
              value: "true"
          envFrom:
            - configMapRef:
                name: bridge-ope-scale-out
            - secretRef:
                name: bridge-ope-database
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9464
          # The standard gRPC health service: NOT_SERVING until the store answers.
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 10
            periodSeconds: 20
            failureThreshold: 3
          resources:
            # Evaluations sample on OPE_SAMPLER_THREADS cores each, OPE_MAX_CONCURRENT_EVALUATIONS
            # at a time; an upload holds its file in memory up to OPE_MAX_UPLOAD_MIB.
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 6Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tokens
              mountPath: /etc/bridge-ope/tokens
              readOnly: true
            - name: tls
              mountPath: /etc/bridge-ope/tls
              readOnly: true
            # Evaluations of large requests spill rollouts to temporary files (OPE_SPILL_DIR).
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir: {}
        - name: tokens
          secret:
            secretName: bridge-ope-tokens
        - name: tls
          secret:
            secretName: bridge-ope-tls
---
apiVersion: v1
kind: Service
metadata:
  name: bridge-ope
  labels:
    app.kubernetes.io/name: bridge-ope
spec:
  selector:
    app.kubernetes.io/name: bridge-ope
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9464
      targetPort: metrics
