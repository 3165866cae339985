# ClusterIP Service for HTTP (health, metrics, JSON API), the openpi websocket and gRPC.
# gRPC through this Service is balanced per connection, not per request: kube-proxy is an L4
# balancer and a robot keeps one long-lived HTTP/2 connection, so all of its requests (and a
# client multiplexing many robots over one channel) stay on one pod. Use the headless Service with
# client-side round_robin, or an L7 gRPC-aware proxy (Envoy, Linkerd, Istio, a Gateway API
# GRPCRoute); see deploy/README.md.
apiVersion: v1
kind: Service
metadata:
  name: imle-vla
  labels:
    app.kubernetes.io/name: imle-vla
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: imle-vla
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    - name: http
      port: 8080
      targetPort: http
      appProtocol: http
    - name: ws
      port: 8000
      targetPort: ws
      appProtocol: http   # websocket upgrade over HTTP/1.1
