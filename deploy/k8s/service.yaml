apiVersion: v1
kind: Service
metadata:
  name: unidwm
spec:
  selector:
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 8080
      targetPort: http
    - name: grpc
      port: 8081
      targetPort: grpc
      # Lets gRPC-aware proxies balance per stream rather than per connection.
      appProtocol: kubernetes.io/h2c
