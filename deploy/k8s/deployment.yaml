apiVersion: apps/v1
kind: Deployment
metadata:
  name: unidwm
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/component: server
  strategy:
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/component: server
    spec:
      # preStop sleep (5 s, so endpoints stop sending) + the server's grace (25 s) + margin.
      terminationGracePeriodSeconds: 35
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: unidwm
          image: unidwm
          args: ["serve"]
          env:
            - name: UNIDWM_ADDR
              value: 0.0.0.0:8080
            - name: UNIDWM_GRPC_ADDR
              value: 0.0.0.0:8081
            - name: UNIDWM_LOG_FORMAT
              value: json
            - name: UNIDWM_THREADS
              value: "2"
            - name: UNIDWM_SHUTDOWN_GRACE_S
              value: "25"
          ports:
            - name: http
              containerPort: 8080
            - name: grpc
              containerPort: 8081
          readinessProbe:
            httpGet:
              path: /health/ready
              port: http
            periodSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /health/live
              port: http
            initialDelaySeconds: 10
            periodSeconds: 10
          lifecycle:
            preStop:
              # Keep serving while the endpoint removal reaches every proxy, then SIGTERM.
              sleep:
                seconds: 5
          resources:
            requests:
              cpu: "2"
              memory: 256Mi
            limits:
              cpu: "2"
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
