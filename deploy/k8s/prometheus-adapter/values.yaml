# Values for the prometheus-adapter Helm chart (prometheus-community/prometheus-adapter), which
# serves Prometheus series through the custom metrics API (custom.metrics.k8s.io) that
# deploy/k8s/base/hpa.yaml reads.
#   helm install prometheus-adapter prometheus-community/prometheus-adapter \
#     -n monitoring -f deploy/k8s/prometheus-adapter/values.yaml
# What it needs: a Prometheus that scrapes the pods (the Deployment's prometheus.io/* annotations,
# or a ServiceMonitor with the Prometheus Operator: ../monitoring/servicemonitor.yaml) and
# attaches `namespace` and `pod` labels to their series, which the overrides below map to
# Kubernetes objects. Check with:
#   kubectl get --raw "/apis/custom.metrics.k8s.io/v1beta1/namespaces/default/pods/*/imle_vla_queue_depth"
prometheus:
  url: http://prometheus-server.monitoring.svc
  port: 80
rules:
  default: false
  custom:
    - seriesQuery: 'imle_vla_queue_depth{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: "^imle_vla_queue_depth$"
        as: imle_vla_queue_depth
      # A gauge: the latest value per pod (max over the scrape's duplicates, if any).
      metricsQuery: 'max by (<<.GroupBy>>) (<<.Series>>{<<.LabelMatchers>>})'
