# Headless Service: DNS returns every ready pod's address, so gRPC clients balance themselves:
#   grpc.insecure_channel("dns:///imle-vla-headless.<namespace>.svc.cluster.local:50051",
#       options=[("grpc.lb_policy_name", "round_robin")])
# Clients re-resolve when a connection drops; pods that are not ready are left out of DNS.
apiVersion: v1
kind: Service
metadata:
  name: imle-vla-headless
  labels:
    app.kubernetes.io/name: imle-vla
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: imle-vla
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
