# Training workers: each claims queued jobs from the shared Postgres database (FOR UPDATE SKIP
# LOCKED, so no job is claimed twice), trains under a lease it renews, and stores checkpoints and
# the model there. Scale with `kubectl scale deployment/bridge-ope-worker --replicas=N`; a worker
# that is stopped or dies leaves its job to its lease, and another worker resumes it from the
# last checkpoint. No port serves gRPC: the probes ask the metrics endpoint, which answers while
# the process runs.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bridge-ope-worker
  labels:
    app.kubernetes.io/name: bridge-ope
    app.kubernetes.io/component: worker
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: bridge-ope
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bridge-ope
        app.kubernetes.io/component: worker
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      # A stopping worker finishes its current checkpoint write; the job's lease covers the rest.
      terminationGracePeriodSeconds: 30
      containers:
        - name: worker
          image: bridge-ope:latest  # built from deploy/Dockerfile
          args: ["worker"]
          env:
            # The pod's name identifies the worker in job records and logs.
            - name: OPE_WORKER_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          envFrom:
            - configMapRef:
                name: bridge-ope-scale-out
            - secretRef:
                name: bridge-ope-database
          ports:
            - name: metrics
              containerPort: 9464
          readinessProbe:
            httpGet:
              path: /metrics
              port: metrics
            periodSeconds: 10
          livenessProbe:
            httpGet:
              path: /metrics
              port: metrics
            initialDelaySeconds: 10
            periodSeconds: 20
            failureThreshold: 3
          resources:
            # One job at a time; a Hopper-size CDSB job peaks near 1 GiB and uses the cores it has.
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir: {}
