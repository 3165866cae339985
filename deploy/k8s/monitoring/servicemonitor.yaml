# For clusters running the Prometheus Operator: scrape every imle-vla pod's /metrics through the
# Service's http port. The operator adds the namespace and pod labels prometheus-adapter needs.
# (Not part of the kustomizations: it needs the operator's CRDs.)
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: imle-vla
  labels:
    app.kubernetes.io/name: imle-vla
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: imle-vla
  endpoints:
    - port: http
      path: /metrics
      interval: 5s
