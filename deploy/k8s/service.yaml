apiVersion: v1
kind: Service
metadata:
  name: unidwm
spec:
  selector:
    app.kubernetes.io/component: server
  # A streaming session lives in one replica's memory: kube-proxy keeps each client address on
  # the replica it first reached (for the TTL of an idle car, 10 min), so a car's HTTP pushes
  # find their session. When a replica goes away the client replays its window into a new
  # session on another (docs/deploy.md).
  sessionAffinity: ClientIP
  sessionAffinityConfig:
    clientIP:
      timeoutSeconds: 600
  ports:
    - name: http
      port: 8080
      targetPort: http
    - name: grpc
      port: 8081
      targetPort: grpc
      # Lets gRPC-aware proxies balance per stream rather than per connection.
      appProtocol: kubernetes.io/h2c
