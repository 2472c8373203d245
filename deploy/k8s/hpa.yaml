# Scales on the engine queue (unidwm_queue_depth, served to the HPA by the Prometheus adapter
# as a pods metric; rule in docs/deploy.md), and on CPU when that metric is unavailable.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: unidwm
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: unidwm
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Pods
      pods:
        metric:
          name: unidwm_queue_depth
        target:
          type: AverageValue
          averageValue: "2"
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
