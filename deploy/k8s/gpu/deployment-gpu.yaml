# Strategic-merge patch over base/deployment.yaml.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: imle-vla
spec:
  # One GPU per pod: scaling out is adding GPUs; start with one and let the HPA add more.
  replicas: 1
  template:
    spec:
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: server
          # pi0.5 in bf16 on the GPU: about 7 GiB of device memory; host memory holds the
          # checkpoint while it loads.
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
            limits:
              memory: 24Gi
              nvidia.com/gpu: 1
