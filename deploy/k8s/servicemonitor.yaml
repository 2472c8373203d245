# Prometheus Operator: scrape /metrics of every replica.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: unidwm
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: unidwm
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
