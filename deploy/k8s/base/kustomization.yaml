# CPU deployment of the IMLE-VLA policy server: `kubectl apply -k deploy/k8s/base`.
# Point the image at a registry your cluster can pull from: add `newName:` below, e.g.
#   newName: registry.example.com/imle-vla
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: imle-vla
resources:
  - configmap.yaml
  - deployment.yaml
  - service.yaml
  - service-headless.yaml
  - pdb.yaml
  - hpa.yaml
images:
  - name: imle-vla
    newTag: cpu
