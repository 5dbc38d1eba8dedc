# Voluntary disruptions (node drains, upgrades) take one replica at a time; its robots move to the others.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: contextflow-serve
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: contextflow-serve}
