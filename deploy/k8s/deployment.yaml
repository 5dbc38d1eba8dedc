# contextflow-serve replicas, one GPU each (docs/DEPLOY.md). Validated by tests/test_deploy_k8s.py.
# Needs: the image (Dockerfile), a PVC holding the checkpoint folder, and the auth token as a Secret:
#   kubectl create secret generic contextflow-auth --from-literal=token="$(openssl rand -hex 32)"
apiVersion: apps/v1
kind: Deployment
metadata:
  name: contextflow-serve
  labels: {app.kubernetes.io/name: contextflow-serve}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: contextflow-serve}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}  # a new replica is ready before an old one drains
  template:
    metadata:
      labels: {app.kubernetes.io/name: contextflow-serve}
      annotations:  # Prometheus' kubernetes_sd pod scraping convention; /metrics needs no token
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # preStop sleep (10 s) + the server's --drain-timeout (30 s) + 5 s of margin: SIGKILL never cuts a drain.
      terminationGracePeriodSeconds: 45
      containers:
        - name: contextflow-serve
          image: contextflow-serve:0.1.0  # docker build -t contextflow-serve:0.1.0 . (push to your registry)
          # The image's entrypoint is `contextflow-serve --host 0.0.0.0 --port 8000 --device auto`.
          args: ["--ckpt", "/ckpt", "--grpc-port", "50051", "--max-sessions", "64", "--drain-timeout", "30",
                 "--log-level", "INFO"]
          env:
            - name: CONTEXTFLOW_AUTH_TOKEN  # read by contextflow-serve; kept out of the process list
              valueFrom:
                secretKeyRef: {name: contextflow-auth, key: token}
          ports:
            - {name: ws, containerPort: 8000, protocol: TCP}
            - {name: grpc, containerPort: 50051, protocol: TCP}  # gRPC (h2c), the same sessions and limits
          resources:
            requests: {cpu: "4", memory: 16Gi, nvidia.com/gpu: 1}
            limits: {memory: 32Gi, nvidia.com/gpu: 1}
          # The server listens only once the model is loaded and warmed up; give the first load time.
          startupProbe:
            httpGet: {path: /healthz, port: ws}
            periodSeconds: 5
            failureThreshold: 60
          # Kubernetes' native gRPC probe (grpc.health.v1.Health, service ""): NOT_SERVING from the first moment
          # of a drain, and no answer while loading (the port opens once the model is warm): no new sessions of
          # either transport are sent here then. (A grpc probe's port is a number: 50051, the `grpc` port.)
          readinessProbe:
            grpc: {port: 50051}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: ws}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          lifecycle:
            preStop:
              # Let the endpoints controller and every proxy drop this pod before SIGTERM closes the listener;
              # then SIGTERM drains: in-flight calls are answered, sessions closed with 1001, robots reconnect
              # through the Service to another replica and re-send their demo.
              exec: {command: ["sleep", "10"]}
          securityContext: {allowPrivilegeEscalation: false}
          volumeMounts:
            - {name: ckpt, mountPath: /ckpt, readOnly: true}
      volumes:
        - name: ckpt
          persistentVolumeClaim: {claimName: contextflow-checkpoint, readOnly: true}
