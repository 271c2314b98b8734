apiVersion: v1
kind: Service
metadata:
  name: bridge-ope
  labels:
    app.kubernetes.io/name: bridge-ope
spec:
  selector:
    app.kubernetes.io/name: bridge-ope
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9464
      targetPort: metrics
