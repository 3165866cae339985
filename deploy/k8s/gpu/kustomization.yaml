# CUDA variant: the same objects as base with the CUDA image and one GPU per pod.
#   kubectl apply -k deploy/k8s/gpu
# Needs the NVIDIA device plugin (or GPU Operator) so nodes advertise nvidia.com/gpu, and nodes
# whose driver supports the image's CUDA version (13.0: driver >= 580).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../base
images:
  - name: imle-vla
    newTag: cuda
patches:
  - path: deployment-gpu.yaml
