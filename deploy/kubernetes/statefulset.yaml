# One pod: the gRPC server with its in-process training worker, on the embedded SQLite store in a
# persistent volume. SQLite is one file on one volume, so this does not scale out: several
# workers on several machines share a Postgres database instead (deploy/kubernetes/scale-out/).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: bridge-ope
  labels:
    app.kubernetes.io/name: bridge-ope
spec:
  serviceName: bridge-ope
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: bridge-ope
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bridge-ope
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: bridge-ope
          image: bridge-ope:latest  # built from deploy/Dockerfile
          args: ["serve"]
          envFrom:
            - configMapRef:
                name: bridge-ope
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9464
          # The standard gRPC health service: NOT_SERVING until the store answers and the worker
          # has started.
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
            # Training and sampling use every core they are given (OPE_SAMPLER_THREADS); a
            # Hopper-size CDSB job peaks near 1 GiB, an upload holds its file in memory up to
            # OPE_MAX_UPLOAD_MIB.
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
            - name: data
              mountPath: /data
            - name: tokens
              mountPath: /etc/bridge-ope/tokens
              readOnly: true
            - name: tls
              mountPath: /etc/bridge-ope/tls
              readOnly: true
            # The root filesystem is read-only; SQLite may spill large sorts to temporary files.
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
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
