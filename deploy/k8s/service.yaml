# The address robots connect to: ws://contextflow-serve:8000 inside the cluster (docs/DEPLOY.md).
apiVersion: v1
kind: Service
metadata:
  name: contextflow-serve
  labels: {app.kubernetes.io/name: contextflow-serve}
spec:
  selector: {app.kubernetes.io/name: contextflow-serve}
  ports:
    - {name: ws, port: 8000, targetPort: ws, protocol: TCP}
    # grpc://contextflow-serve:50051; each client session is its own HTTP/2 connection, so kube-proxy's
    # per-connection balancing spreads sessions as it does websockets
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: kubernetes.io/h2c}
  # One connection is one session and holds it for its life; any replica can rebuild a session from the demo the
  # client re-sends, so nothing is pinned across connections.
  sessionAffinity: None
