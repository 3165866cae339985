# Keep at least one server during voluntary disruptions (node drains, upgrades).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: imle-vla
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: imle-vla
