# CPU deployment of the IMLE-VLA policy server: `kubectl apply -k deploy/k8s/base`.
# Set the image to one your cluster can pull, e.g.
#   cd deploy/k8s/base && kustomize edit set image imle-vla=registry.example.com/imle-vla:cpu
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
