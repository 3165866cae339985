# Scale on the server's own queue depth (requests admitted and waiting for a batch): a rising
# queue means the model threads are saturated, which CPU utilisation shows late or not at all on
# a GPU pod. The metric reaches the HPA through the custom metrics API, served by
# prometheus-adapter with deploy/k8s/prometheus-adapter/values.yaml; without it this HPA reports
# "unable to fetch metrics" and does nothing.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: imle-vla
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: imle-vla
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric:
          name: imle_vla_queue_depth
        target:
          type: AverageValue
          # About one full batch waiting per pod (IMLE_VLA_MAX_BATCH_SIZE=8).
          averageValue: "8"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      # A new pod costs a model load and warm-up: don't give it back on a short lull.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
