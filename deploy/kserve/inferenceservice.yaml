# UniDWM as a KServe custom predictor. KServe routes one port per container, so the server runs
# in single-port mode: HTTP/1.1 (task API, OIP REST) and gRPC (h2c) on 8080.
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: unidwm
  annotations:
    # Scale on concurrent requests per replica (the engine runs one batch at a time).
    autoscaling.knative.dev/target: "4"
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 8
    # Streaming sessions live in one replica's memory; KServe's router keeps a gRPC Drive
    # stream on its connection, HTTP sessions need the id's replica (docs/deploy.md).
    timeout: 60
    containers:
      - name: kserve-container
        image: unidwm:0.1.0
        args: ["serve", "--single-port"]
        env:
          # KServe's storage initializer downloads STORAGE_URI into /mnt/models.
          - name: STORAGE_URI
            value: pvc://unidwm-models/sim
          - name: UNIDWM_MODEL
            value: /mnt/models
          - name: UNIDWM_ADDR
            value: 0.0.0.0:8080
          - name: UNIDWM_LOG_FORMAT
            value: json
          - name: UNIDWM_THREADS
            value: "2"
          - name: UNIDWM_SHUTDOWN_GRACE_S
            value: "25"
        ports:
          - name: h2c
            containerPort: 8080
            protocol: TCP
        readinessProbe:
          httpGet:
            path: /v2/health/ready
            port: 8080
          periodSeconds: 2
          failureThreshold: 2
        livenessProbe:
          httpGet:
            path: /v2/health/live
            port: 8080
          initialDelaySeconds: 10
          periodSeconds: 10
        # Measured: 115 MiB peak RSS for the default model under load; 2 cores are what one
        # replica's engine uses (docs/deploy.md).
        resources:
          requests:
            cpu: "2"
            memory: 256Mi
          limits:
            cpu: "2"
            memory: 512Mi
